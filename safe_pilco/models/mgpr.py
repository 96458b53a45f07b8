"""Multi-output exact GP regression with SE-ARD kernels (``MGPR``).

``D`` independent GPs share the training inputs ``X: (n, E)``; output ``a`` has targets
``Y[:, a]``, the kernel ``k_a(x, x') = σ²_{f,a} exp(-½ (x - x')ᵀ diag(ℓ_a)⁻² (x - x'))`` and
the noise variance ``σ²_{n,a}``. The posterior of the latent ``f_a`` at a test input ``x`` is
``μ_a(x) = k_a(x, X) β_a`` with ``β_a = (K_a + σ²_{n,a} I)⁻¹ y_a`` and
``σ²_a(x) = σ²_{f,a} - k_a(x, X) (K_a + σ²_{n,a} I)⁻¹ k_a(X, x)``; at a Gaussian input the
moments are matched exactly (:func:`~safe_pilco.moments.se.se_moment_match`).

Naming: ``E`` inputs and ``D`` outputs, because in PILCO the outputs are the ``D`` state
coordinates (their increments) and the inputs ``[x, u]``. pilco-matlab's ``gp0``/``gp1``/
``gpr`` name the same sizes the other way round (``D`` inputs, ``E`` outputs). Its
hyperparameters ``hyp: (E + 2, D)`` (in safe_pilco's names) are log standard deviations,
``[log ℓ; log σ_f; log σ_n]`` per output, where safe_pilco takes ``ℓ``, ``σ²_f`` and ``σ²_n``:
:meth:`MGPR.from_pilco_matlab` and :meth:`MGPR.pilco_matlab_hyp` convert (``docs/porting.md``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from .. import progress
from .._validation import (
    as_tensor,
    check_exact_dims,
    check_finite,
    check_gaussian,
    check_last_dims,
    check_positive,
)
from ..errors import NumericalError
from ..linalg import jittered_cholesky
from ..moments.se import SETerms, se_ard_kernel, se_moment_match
from ..optim import Evaluation, minimize_lbfgs
from .evidence import se_log_evidence

logger = logging.getLogger(__name__)

#: Curb exponent and limits of the hyperparameter penalty (the values of PILCO's ``hypCurb``):
#: lengthscales may grow to ``LENGTHSCALE_CURB`` times the input standard deviation and the
#: signal-to-noise ratio ``σ_f / σ_n`` to ``SNR_CURB`` before the penalty ``(log ratio / log
#: limit)^p`` becomes noticeable.
CURB_POWER = 30
LENGTHSCALE_CURB = 100.0
SNR_CURB = 500.0
#: L-BFGS settings of the evidence maximisation (``max_iter`` is ``fit``'s ``maxiter``).
_FIT_LBFGS = {
    "lr": 1.0,
    "line_search_fn": "strong_wolfe",
    "tolerance_grad": 1e-9,
    "tolerance_change": 1e-12,
}


@dataclass
class FitResult:
    """Outcome of :meth:`MGPR.fit`.

    Attributes:
        log_marginal_likelihood: ``(D,)`` final log evidence ``log p(y_a | X, θ_a)`` per output.
        objective: ``(restarts, D)`` penalised negative log evidence reached by each restart.
        best_restart: ``(D,)`` index of the restart kept for each output.
        lengthscales, signal_variance, noise_variance: the kept hyperparameters, ``(D, E)``,
            ``(D,)``, ``(D,)``.
        seconds: wall time of the fit; messages: notes on restarts that failed or rolled back.

    Example:
        >>> import torch
        >>> X = torch.linspace(-2, 2, 8, dtype=torch.float64)[:, None]
        >>> gp = MGPR(X, torch.sin(X))
        >>> result = gp.fit(restarts=2, maxiter=5, seed=0)
        >>> tuple(result.objective.shape), tuple(result.best_restart.shape)  # (restarts, D), (D,)
        ((2, 1), (1,))
        >>> bool(torch.equal(result.noise_variance, gp.noise_variance.detach()))  # what was kept
        True
    """

    log_marginal_likelihood: Tensor
    objective: Tensor
    best_restart: Tensor
    lengthscales: Tensor
    signal_variance: Tensor
    noise_variance: Tensor
    seconds: float = 0.0
    messages: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        lines = [f"GP fit ({self.objective.shape[0]} restarts, {self.seconds:.2f} s):"]
        for a in range(self.log_marginal_likelihood.shape[0]):
            lines.append(
                f"  output {a}: log evidence {float(self.log_marginal_likelihood[a]):.3f} "
                f"(restart {int(self.best_restart[a])}), signal var "
                f"{float(self.signal_variance[a]):.3g}, noise var {float(self.noise_variance[a]):.3g}"
            )
        lines.extend(f"  note: {m}" for m in self.messages)
        return "\n".join(lines)


class MGPR(nn.Module):
    """D independent GPs with SE-ARD kernels on shared inputs.

    Output ``a`` models ``y_a = f_a(x) + ε``, ``f_a ~ GP(0, k_a)``, ``ε ~ N(0, σ²_{n,a})`` with
    ``k_a(x, x') = σ²_{f,a} exp(-½ (x - x')ᵀ diag(ℓ_a)⁻² (x - x'))``.

    Args:
        X: ``(n, E)`` training inputs.
        Y: ``(n, D)`` training targets.
        lengthscales: ``(D, E)`` (or ``(E,)`` shared), default: the input standard deviations.
        signal_variance: ``(D,)``, default: the target variances.
        noise_variance: ``(D,)``, default: 1 % of the target variances (at least twice the floor).
        noise_floor: lower bound on every noise variance (kept during fitting; avoids the
            Cholesky failures of a collapsing noise level). A noise variance must exceed it:
            the default ``1e-6`` rejects a noise standard deviation ``σ_n <= 1e-3`` (pass a
            smaller ``noise_floor`` for such a fixed noise).

    Example:
        >>> import math, torch
        >>> one = torch.ones(1, 1, dtype=torch.float64)  # one training point x = 0, y = 1
        >>> gp = MGPR(0 * one, one, lengthscales=[1.0], signal_variance=1.0, noise_variance=0.01)
        >>> mean, var = gp.predict(one)  # at x = 1: k = e^{-½}
        >>> abs(mean.item() - math.exp(-0.5) / 1.01) < 1e-15, abs(var.item() - (1 - math.exp(-1) / 1.01)) < 1e-15
        (True, True)
        >>> MGPR(0 * one, one, noise_variance=1e-6)  # σ_n = 1e-3 is at the default floor
        Traceback (most recent call last):
        ...
        ValueError: noise_variance: expected values > noise_floor = 1e-06, got min 1e-06 (pass a smaller noise_floor to allow it)
        >>> round(MGPR(0 * one, one, noise_variance=1e-6, noise_floor=1e-8).noise_variance.item(), 15)
        1e-06

    Hyperparameters are stored as unconstrained logs (``noise = floor + exp(raw)``) so they stay
    positive. ``predict`` and ``moment_match`` treat the data and hyperparameters as constants
    (the factorisations are cached, detached, and rebuilt when data or hyperparameters change);
    they are differentiable with respect to their own inputs. Everything follows the dtype and
    device of ``X`` (float64 by default for non-float input).
    """

    def __init__(
        self,
        X: Tensor,
        Y: Tensor,
        lengthscales: Tensor | None = None,
        signal_variance: Tensor | None = None,
        noise_variance: Tensor | None = None,
        *,
        noise_floor: float = 1e-6,
    ) -> None:
        super().__init__()
        if not (noise_floor >= 0.0 and math.isfinite(noise_floor)):
            raise ValueError(f"noise_floor: expected a finite value >= 0, got {noise_floor}")
        self.noise_floor = float(noise_floor)
        X, Y = self._checked_data(X, Y)
        self.register_buffer("_X", X)
        self.register_buffer("_Y", Y)
        E = X.shape[1]
        D = Y.shape[1]
        factory = {"dtype": X.dtype, "device": X.device}
        self._log_lengthscales = nn.Parameter(torch.zeros(D, E, **factory))
        self._log_signal_variance = nn.Parameter(torch.zeros(D, **factory))
        self._raw_noise = nn.Parameter(torch.zeros(D, **factory))
        defaults = self._default_hyperparameters()
        self.set_hyperparameters(
            lengthscales=defaults[0] if lengthscales is None else lengthscales,
            signal_variance=defaults[1] if signal_variance is None else signal_variance,
            noise_variance=defaults[2] if noise_variance is None else noise_variance,
        )
        self._cache_key: tuple | None = None
        self._cache: tuple[SETerms, Tensor] | None = None

    @classmethod
    def from_pilco_matlab(cls, X: Tensor, Y: Tensor, hyp: Tensor, **kwargs: object) -> MGPR:
        """A GP with pilco-matlab's log-hyperparameters (``dynmodel.hyp``).

        ``hyp: (E + 2, D)``, one column per output, ``[log ℓ_1 … log ℓ_E; log σ_f; log σ_n]``
        (log standard deviations; a vector ``(E + 2,)`` when ``D = 1``), becomes
        ``lengthscales = exp(hyp[:E])ᵀ: (D, E)``, ``signal_variance = exp(2 hyp[E])`` and
        ``noise_variance = exp(2 hyp[E + 1])``. Without a ``noise_floor`` keyword the floor is
        the default ``1e-6``, lowered to half the smallest noise variance where that is smaller
        (pilco-matlab has no floor). Further keyword arguments go to the constructor (e.g.
        ``num_inducing`` for :class:`~safe_pilco.models.SparseMGPR`).

        Example:
            >>> import math, torch
            >>> X, Y = torch.zeros(1, 2, dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64)
            >>> hyp = torch.log(torch.tensor([0.5, 2.0, 3.0, 1e-4], dtype=torch.float64))
            >>> gp = MGPR.from_pilco_matlab(X, Y, hyp)
            >>> gp.lengthscales.tolist(), round(gp.signal_variance.item(), 12), gp.noise_variance.item() < 1.1e-8
            ([[0.5, 2.0]], 9.0, True)
            >>> bool(torch.allclose(gp.pilco_matlab_hyp()[:, 0], hyp))  # and back
            True
        """
        x = as_tensor(X, "X")
        y = as_tensor(Y, "Y", dtype=x.dtype)
        if x.dim() != 2 or y.dim() != 2:
            raise ValueError(
                f"X {tuple(x.shape)}, Y {tuple(y.shape)}: expected shapes (n, E) and (n, D)"
            )
        E, D = x.shape[1], y.shape[1]
        h = as_tensor(hyp, "hyp", dtype=x.dtype, device=x.device)
        if h.dim() == 1 and D == 1:
            h = h[:, None]
        if tuple(h.shape) != (E + 2, D):
            raise ValueError(
                f"hyp: expected shape (E + 2, D) = ({E + 2}, {D}) (log lengthscales, log signal "
                f"std, log noise std per output), got {tuple(h.shape)}"
            )
        check_finite(h, "hyp")
        noise = (2.0 * h[E + 1]).exp()
        if kwargs.get("noise_floor") is None:
            kwargs["noise_floor"] = min(1e-6, 0.5 * float(noise.min()))
        return cls(
            x,
            y,
            lengthscales=h[:E].T.exp(),
            signal_variance=(2.0 * h[E]).exp(),
            noise_variance=noise,
            **kwargs,  # type: ignore[arg-type]
        )

    def pilco_matlab_hyp(self) -> Tensor:
        """The hyperparameters as pilco-matlab's ``hyp: (E + 2, D)``: ``[log ℓ; log σ_f;
        log σ_n]`` per output column (detached; the inverse of :meth:`from_pilco_matlab`).

        Example:
            >>> import torch
            >>> gp = MGPR(torch.zeros(3, 2, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64))
            >>> tuple(gp.pilco_matlab_hyp().shape)  # E = 2 inputs, D = 1 output
            (4, 1)
        """
        with torch.no_grad():
            return torch.cat(
                [
                    self.lengthscales.T,
                    self.signal_variance.sqrt()[None],
                    self.noise_variance.sqrt()[None],
                ]
            ).log()

    # ----------------------------------------------------------------------------------- data
    def _checked_data(self, X: object, Y: object) -> tuple[Tensor, Tensor]:
        X = as_tensor(X, "X")
        Y = as_tensor(Y, "Y", dtype=X.dtype, device=X.device)
        if X.dim() == 1:
            raise ValueError(f"X: expected shape (n, E), got {tuple(X.shape)} (a 1-D tensor)")
        check_exact_dims(X, "X", (None, None), "(n, E)")
        if Y.dim() == 1:
            raise ValueError(f"Y: expected shape (n, D), got {tuple(Y.shape)} (a 1-D tensor)")
        check_exact_dims(Y, "Y", (None, None), "(n, D)")
        if X.shape[0] != Y.shape[0]:
            raise ValueError(
                f"X {tuple(X.shape)} and Y {tuple(Y.shape)}: expected the same number of rows n"
            )
        if X.shape[0] == 0 or X.shape[1] == 0 or Y.shape[1] == 0:
            raise ValueError(
                f"X {tuple(X.shape)}, Y {tuple(Y.shape)}: expected n >= 1, E >= 1 and D >= 1"
            )
        check_finite(X, "X")
        check_finite(Y, "Y")
        return X.detach().clone(), Y.detach().clone()

    def set_data(self, X: Tensor, Y: Tensor) -> None:
        """Replace the training data (``X: (n, E)``, ``Y: (n, D)`` with the same E and D; ``n``
        may change). The hyperparameters are kept; the cached factorisation is rebuilt."""
        X, Y = self._checked_data(X, Y)
        if X.shape[1] != self.input_dim or Y.shape[1] != self.output_dim:
            raise ValueError(
                f"X {tuple(X.shape)}, Y {tuple(Y.shape)}: expected (n, {self.input_dim}) and "
                f"(n, {self.output_dim}) to match the model's hyperparameters"
            )
        self._X = X.to(self._X)
        self._Y = Y.to(self._X)
        self._cache_key = None

    @property
    def X(self) -> Tensor:
        """``(n, E)`` training inputs."""
        return self._X

    @property
    def Y(self) -> Tensor:
        """``(n, D)`` training targets."""
        return self._Y

    @property
    def num_data(self) -> int:
        """``n``, the number of training pairs."""
        return self._X.shape[0]

    @property
    def input_dim(self) -> int:
        """``E``, the input dimension (pilco-matlab's ``D``)."""
        return self._X.shape[1]

    @property
    def output_dim(self) -> int:
        """``D``, the number of outputs (pilco-matlab's ``E``)."""
        return self._Y.shape[1]

    # ------------------------------------------------------------------------ hyperparameters
    @property
    def lengthscales(self) -> Tensor:
        """``(D, E)`` SE-ARD lengthscales ``ℓ``."""
        return self._log_lengthscales.exp()

    @property
    def signal_variance(self) -> Tensor:
        """``(D,)`` signal variances ``σ²_f``."""
        return self._log_signal_variance.exp()

    @property
    def noise_variance(self) -> Tensor:
        """``(D,)`` observation noise variances ``σ²_n`` (>= ``noise_floor``)."""
        return self.noise_floor + self._raw_noise.exp()

    def _default_hyperparameters(self) -> tuple[Tensor, Tensor, Tensor]:
        X, Y = self._X, self._Y
        D, E = Y.shape[1], X.shape[1]
        if X.shape[0] > 1:
            x_std = X.std(0)
            y_var = Y.var(0)
        else:
            x_std = torch.ones(E, dtype=X.dtype, device=X.device)
            y_var = torch.ones(D, dtype=X.dtype, device=X.device)
        x_std = torch.where(x_std > 0, x_std, torch.ones_like(x_std))
        y_var = torch.where(y_var > 1e-12, y_var, torch.ones_like(y_var))
        noise = torch.maximum(0.01 * y_var, torch.full_like(y_var, 2.0 * self.noise_floor + 1e-12))
        return x_std.expand(D, E).clone(), y_var, noise

    def set_hyperparameters(
        self,
        lengthscales: Tensor | None = None,
        signal_variance: Tensor | None = None,
        noise_variance: Tensor | None = None,
    ) -> None:
        """Set any of the hyperparameters (validated; shapes ``(D, E)`` or ``(E,)``, ``(D,)``)."""
        D, E = self._log_lengthscales.shape
        with torch.no_grad():
            if lengthscales is not None:
                ell = as_tensor(lengthscales, "lengthscales").to(self._X)
                if ell.shape == (E,):
                    ell = ell.expand(D, E)
                if ell.shape != (D, E):
                    raise ValueError(
                        f"lengthscales: expected shape ({D}, {E}) or ({E},), got {tuple(ell.shape)}"
                    )
                check_positive(ell, "lengthscales")
                self._log_lengthscales.copy_(ell.log())
            if signal_variance is not None:
                sf2 = as_tensor(signal_variance, "signal_variance").to(self._X)
                if sf2.dim() == 0:
                    sf2 = sf2.expand(D)
                if sf2.shape != (D,):
                    raise ValueError(
                        f"signal_variance: expected shape ({D},), got {tuple(sf2.shape)}"
                    )
                check_positive(sf2, "signal_variance")
                self._log_signal_variance.copy_(sf2.log())
            if noise_variance is not None:
                sn2 = as_tensor(noise_variance, "noise_variance").to(self._X)
                if sn2.dim() == 0:
                    sn2 = sn2.expand(D)
                if sn2.shape != (D,):
                    raise ValueError(
                        f"noise_variance: expected shape ({D},), got {tuple(sn2.shape)}"
                    )
                check_finite(sn2, "noise_variance")
                if bool((sn2 <= self.noise_floor).any()):
                    raise ValueError(
                        f"noise_variance: expected values > noise_floor = {self.noise_floor:g}, got "
                        f"min {float(sn2.min()):.3g} (pass a smaller noise_floor to allow it)"
                    )
                self._raw_noise.copy_((sn2 - self.noise_floor).log())
        self._cache_key = None

    def parameter_state(self) -> dict[str, Tensor]:
        """The unconstrained parameters exactly as stored (detached copies), by name.

        Unlike the constrained :attr:`lengthscales`, :attr:`signal_variance` and
        :attr:`noise_variance` (``exp`` of the stored logs, whose ``log`` need not give the same
        bits back, and which cannot express a noise at exactly its floor), these round-trip
        bit for bit through :meth:`load_parameter_state`: what fitting produces, loading accepts.
        For :class:`SparseMGPR` they include the inducing inputs.

        Example:
            >>> import torch
            >>> gp = MGPR(torch.randn(5, 2, dtype=torch.float64), torch.randn(5, 1, dtype=torch.float64))
            >>> copy = MGPR(gp.X, gp.Y)
            >>> copy.load_parameter_state(gp.parameter_state())
            >>> bool(torch.equal(copy.lengthscales, gp.lengthscales))
            True
        """
        return {name: p.detach().clone() for name, p in self.named_parameters()}

    def load_parameter_state(self, state: dict[str, Tensor]) -> None:
        """Set the parameters from :meth:`parameter_state` (shapes must match this model's).

        Raises :class:`ValueError` naming the parameter when one is missing, unknown, of another
        shape, or NaN (``-inf`` is allowed: a noise variance exactly at its floor).
        """
        own = dict(self.named_parameters())
        if set(state) != set(own):
            raise ValueError(f"state: expected the parameters {sorted(own)}, got {sorted(state)}")
        with torch.no_grad():
            for name, param in own.items():
                value = torch.as_tensor(state[name])
                if value.shape != param.shape:
                    raise ValueError(
                        f"state[{name!r}]: expected shape {tuple(param.shape)}, got "
                        f"{tuple(value.shape)}"
                    )
                if bool(torch.isnan(value).any()) or bool((value == math.inf).any()):
                    raise ValueError(f"state[{name!r}]: NaN or +inf values")
                param.copy_(value.to(param))
        self._cache_key = None

    # ------------------------------------------------------------------------- factorisation
    def _state_key(self) -> tuple:
        tensors = (
            self._X,
            self._Y,
            self._log_lengthscales,
            self._log_signal_variance,
            self._raw_noise,
        )
        return tuple((t.data_ptr(), t._version, t.shape) for t in tensors)

    def posterior_terms(self) -> SETerms:
        """Cached :class:`~safe_pilco.moments.se.SETerms` of the posterior (detached)."""
        return self._factorise()[0]

    def _factorise(self) -> tuple[SETerms, Tensor]:
        key = self._state_key()
        if self._cache is not None and self._cache_key == key:
            return self._cache
        with torch.no_grad():
            inv_ell = self._log_lengthscales.detach().neg().exp()
            log_sf2 = self._log_signal_variance.detach().clone()
            K = self._noisy_gram(inv_ell, log_sf2, self.noise_variance.detach())
            chol, _ = jittered_cholesky(K, name="MGPR kernel matrix K + σ²_n I")
            beta = torch.cholesky_solve(self._Y.T[..., None], chol).squeeze(-1)  # (D, n)
            inv_k = torch.cholesky_inverse(chol).contiguous()  # row-major for the pair kernels
            terms = SETerms(
                inputs=self._X,
                inv_lengthscales=inv_ell,
                log_signal_variance=log_sf2,
                beta=beta,
                inv_k=inv_k,
            )
        self._cache, self._cache_key = (terms, chol), key
        return self._cache

    def _noisy_gram(self, inv_ell: Tensor, log_sf2: Tensor, noise: Tensor) -> Tensor:
        K = se_ard_kernel(self._X, self._X, inv_ell, log_sf2)
        return K + noise[:, None, None] * torch.eye(self.num_data, dtype=K.dtype, device=K.device)

    # ----------------------------------------------------------------------------- inference
    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior of the latent ``f`` at deterministic inputs.

        Args:
            x: ``(..., E)`` test inputs.

        Returns:
            mean: ``(..., D)`` ``E[f(x) | data]``; var: ``(..., D)`` ``Var[f(x) | data]``
            (without observation noise).
        """
        x = as_tensor(x, "x", dtype=self._X.dtype, device=self._X.device)
        check_last_dims(x, "x", (self.input_dim,), f"(..., {self.input_dim})")
        check_finite(x, "x")
        terms, chol = self._factorise()
        flat = x.reshape(-1, self.input_dim)
        k_star = se_ard_kernel(flat, self._X, terms.inv_lengthscales, terms.log_signal_variance)
        mean = (k_star * terms.beta[:, None, :]).sum(-1)  # (D, m)
        v = torch.linalg.solve_triangular(chol, k_star.transpose(-1, -2), upper=False)
        var = (terms.log_signal_variance.exp()[:, None] - v.square().sum(-2)).clamp_min(0.0)
        out_shape = (*x.shape[:-1], self.output_dim)
        return mean.T.reshape(out_shape), var.T.reshape(out_shape)

    def moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of ``f(x̃)`` for ``x̃ ~ N(mean, cov)`` (PILCO's ``gp0``).

        Args:
            mean: ``(..., E)`` input mean.
            cov: ``(..., E, E)`` input covariance (positive semi-definite, may be singular).

        Returns:
            mean_f: ``(..., D)``; cov_f: ``(..., D, D)`` (latent f, no observation noise);
            cross_cov: ``(..., E, D)`` ``Cov[x̃, f(x̃)]`` (not premultiplied by ``cov⁻¹``:
            pilco-matlab's ``gp0`` returns ``V = cov⁻¹ Cov[x̃, f(x̃)]`` instead).

        See :func:`safe_pilco.moments.se.se_moment_match` for the formulas and steps.

        Example:
            >>> import math, torch
            >>> one = torch.ones(1, 1, dtype=torch.float64)  # one training point x = 0, y = 1
            >>> gp = MGPR(0 * one, one, lengthscales=[1.0], signal_variance=1.0, noise_variance=0.01)
            >>> m, s = 1.0, 0.5  # E[f] = β σ²_f (1 + s/ℓ²)^{-½} exp(-½ m² / (s + ℓ²))
            >>> mean_f, cov_f, cross = gp.moment_match(m * one[0], s * one)
            >>> abs(mean_f.item() - math.exp(-0.5 / 1.5) / math.sqrt(1.5) / 1.01) < 1e-14
            True
            >>> abs(cross.item() - s * (0 - m) / (s + 1) * mean_f.item()) < 1e-14  # S (S + Λ)⁻¹ Σ β q ν
            True
        """
        E = self.input_dim
        mean = as_tensor(mean, "mean", dtype=self._X.dtype, device=self._X.device)
        cov = as_tensor(cov, "cov", dtype=self._X.dtype, device=self._X.device)
        check_gaussian(mean, cov, E, "mean", "cov")
        mean, cov = torch.broadcast_tensors(mean[..., None], cov)
        terms = self.posterior_terms()
        out = se_moment_match(mean[..., 0], cov, terms)
        _check_moments(out, terms, mean[..., 0])
        return out

    # ------------------------------------------------------------------------------ learning
    def log_marginal_likelihood(self) -> Tensor:
        """``(D,)`` log evidence ``log p(y_a | X, θ_a) = -½ y_aᵀ (K_a + σ²_{n,a} I)⁻¹ y_a
        - ½ log|K_a + σ²_{n,a} I| - n/2 log 2π`` (differentiable in the hyperparameters).

        Example:
            >>> import math, torch
            >>> one = torch.ones(1, 1, dtype=torch.float64)  # n = 1: y ~ N(0, σ²_f + σ²_n)
            >>> gp = MGPR(0 * one, 2 * one, signal_variance=1.0, noise_variance=0.5)
            >>> abs(gp.log_marginal_likelihood().item() + 0.5 * (4 / 1.5 + math.log(2 * math.pi * 1.5))) < 1e-14
            True
        """
        return self._log_evidence(*self._raw_parameters())

    def _log_evidence(self, log_ell: Tensor, log_sf2: Tensor, raw_noise: Tensor) -> Tensor:
        noise = self.noise_floor + raw_noise.exp()
        return se_log_evidence(
            self._X, self._Y, log_ell, log_sf2, noise, name="MGPR kernel matrix during fit"
        )

    def _curb(
        self, log_ell: Tensor, log_sf2: Tensor, raw_noise: Tensor, log_x_std: Tensor
    ) -> Tensor:
        log_sn2 = torch.log(self.noise_floor + raw_noise.exp())
        ls_term = ((log_ell - log_x_std) / math.log(LENGTHSCALE_CURB)) ** CURB_POWER
        snr_term = (0.5 * (log_sf2 - log_sn2) / math.log(SNR_CURB)) ** CURB_POWER
        return ls_term.sum(-1) + snr_term

    def fit(
        self,
        restarts: int = 3,
        maxiter: int = 200,
        *,
        curb: bool = True,
        seed: int | None = None,
        verbose: bool = False,
    ) -> FitResult:
        """Evidence maximisation (type-II MAP) with restarts; the best restart is kept per output.

        Objective per output: ``-log p(y_a | X, θ_a) + curb(θ_a)`` where the curb is PILCO's soft
        barrier ``Σ_e ((log ℓ_ae - log std(x_e)) / log 100)^30 + ((log σ_f - log σ_n) / log 500)^30``
        (negligible inside the limits, steep outside) and ``σ²_n >= noise_floor`` by construction.
        Restart 0 starts from the current hyperparameters, the others from the data-driven
        defaults perturbed log-normally. Each restart runs L-BFGS (strong Wolfe line search) on all
        outputs jointly; since the outputs are independent, the best restart is then chosen for
        each output separately, and copies of its values are written back.

        Progress (restart, evaluations, objective, ``-log evidence`` summed over the outputs,
        elapsed time; a final line with the log evidence returned) goes to the reporter of
        :mod:`safe_pilco.progress`: nothing unless the caller sets one (``with
        safe_pilco.progress.reporting("auto"):``), as the ``safe-pilco`` command does.

        Returns:
            :class:`FitResult` with the final log evidence per output (also logged).
        """
        import time

        if restarts < 1:
            raise ValueError(f"restarts: expected >= 1, got {restarts}")
        if maxiter < 1:
            raise ValueError(f"maxiter: expected >= 1, got {maxiter}")
        start_time = time.perf_counter()
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        X = self._X
        x_std = X.std(0) if X.shape[0] > 1 else torch.ones(X.shape[1], dtype=X.dtype)
        log_x_std = torch.where(x_std > 0, x_std, torch.ones_like(x_std)).log().to(X)
        defaults = [t.log() for t in self._default_hyperparameters()]
        defaults[2] = (defaults[2].exp() - self.noise_floor).clamp_min(1e-300).log()
        current = [p.detach().clone() for p in self._raw_parameters()]
        candidates, objectives, messages = [], [], []

        def penalised(params: Sequence[Tensor]) -> Tensor:
            obj = -self._log_evidence(*params)
            return obj + self._curb(*params[:3], log_x_std) if curb else obj

        shown_nll = [math.inf]  # -log evidence (summed over the outputs) at the last evaluation

        def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
            params = [t.detach().clone().requires_grad_(with_grad) for t in point]
            try:
                nll = -self._log_evidence(*params)
                total = (nll + self._curb(*params[:3], log_x_std) if curb else nll).sum()
            except NumericalError:
                shown_nll[0] = math.inf
                return None  # e.g. a trial point whose kernel matrix is not PD
            shown_nll[0] = float(nll.detach().sum())
            if not (with_grad and bool(torch.isfinite(total))):
                return total.detach(), None
            return total.detach(), list(torch.autograd.grad(total, params))

        options = {**_FIT_LBFGS, "max_iter": maxiter}
        task = progress.task(f"GP fit (n = {X.shape[0]}, {self.output_dim} outputs)")
        shown = progress.OptimizerProgress(
            task, restarts, extra=lambda: {"neg_log_evidence": shown_nll[0]}
        )
        with task:  # silent unless a reporter is set (safe_pilco.progress)
            for r in range(restarts):
                if r == 0:
                    init = current
                else:
                    init = [
                        d + 0.5 * torch.randn(d.shape, generator=gen, dtype=d.dtype).to(d)
                        for d in defaults
                    ] + self._restart_extra_parameters(gen)
                point = [t.detach().clone() for t in init]
                try:
                    run = minimize_lbfgs(init, evaluate, monitor=shown.monitor(r), **options)
                    point = run.point
                    if run.rolled_back:
                        messages.append(f"restart {r}: rolled back to the last finite point")
                    with torch.no_grad():
                        obj = penalised(point)
                except (NumericalError, RuntimeError) as exc:
                    messages.append(f"restart {r} failed: {exc}")
                    obj = torch.full((self.output_dim,), math.inf, dtype=X.dtype, device=X.device)
                obj = torch.where(torch.isfinite(obj), obj, torch.full_like(obj, math.inf))
                candidates.append(point)
                objectives.append(obj.detach())
                if verbose:
                    print(f"  GP restart {r}: objective per output {obj.tolist()}")
            objective = torch.stack(objectives)  # (R, D)
            if not bool(torch.isfinite(objective.min(0).values).all()):
                raise NumericalError(
                    "MGPR.fit: every restart failed for some output: " + "; ".join(messages)
                )
            best = self._keep_best(objective, candidates)
            self._cache_key = None
            with torch.no_grad():
                lml = self.log_marginal_likelihood().detach()
            task.finish(
                restarts=restarts, evaluations=shown.evaluations, log_evidence=float(lml.sum())
            )
        result = FitResult(
            log_marginal_likelihood=lml,
            objective=objective,
            best_restart=best,
            lengthscales=self.lengthscales.detach().clone(),
            signal_variance=self.signal_variance.detach().clone(),
            noise_variance=self.noise_variance.detach().clone(),
            seconds=time.perf_counter() - start_time,
            messages=messages,
        )
        logger.info("%s", result)
        return result

    def _raw_parameters(self) -> list[nn.Parameter]:
        """The fitted parameters; the first three are always ``log ℓ, log σ²_f, raw noise``."""
        return [self._log_lengthscales, self._log_signal_variance, self._raw_noise]

    def _restart_extra_parameters(self, generator: torch.Generator | None) -> list[Tensor]:
        """Starting values of the parameters after the first three, for a fresh restart."""
        return []

    def _keep_best(self, objective: Tensor, candidates: list[list[Tensor]]) -> Tensor:
        """Write back the best restart for each output (they are independent); ``(D,)`` indices.

        ``objective: (R, D)``, ``candidates[r]``: the parameters reached by restart ``r``.
        """
        best = objective.argmin(0)  # (D,)
        outputs = torch.arange(self.output_dim, device=best.device)
        with torch.no_grad():
            for k, param in enumerate(self._raw_parameters()):
                stacked = torch.stack([c[k] for c in candidates])  # (R, D, ...)
                param.copy_(stacked[best, outputs])
        return best


def _check_moments(out: tuple[Tensor, Tensor, Tensor], terms: SETerms, mean: Tensor) -> None:
    """Raise :class:`NumericalError` unless the moment-matched output is finite and every
    variance lies in ``[0, B_a]`` (to round-off), ``B_a = (Σ_i |β_ai| σ²_a)² + σ²_a`` (a bound on
    ``E[f_a²]``: the posterior mean is at most ``Σ_i |β_ai| σ²_a`` in size and the latent
    variance at most ``σ²_a``). Inputs many orders of magnitude of lengthscales away from the
    data lose every digit to cancellation in float64; this reports it instead of returning it.
    """
    cov_f = out[1]
    sf2 = terms.log_signal_variance.exp()
    bound = (terms.beta.abs().sum(-1) * sf2) ** 2 + sf2
    var = cov_f.diagonal(dim1=-2, dim2=-1)
    finite = all(bool(torch.isfinite(t).all()) for t in out)
    if finite and bool(((var >= -1e-9 * bound) & (var <= bound * (1 + 1e-9))).all()):
        return
    scaled = (terms.inputs[:, None, :] - mean.detach().reshape(-1, 1, mean.shape[-1])).abs()
    far = float((scaled[..., None, :] * terms.inv_lengthscales).amax()) if scaled.numel() else 0.0
    raise NumericalError(
        "MGPR.moment_match: the result is not a valid distribution (NaN/inf or a variance outside "
        f"[0, {float(bound.max()):.3g}]); the input mean is up to {far:.3g} lengthscales from the "
        "training inputs, too far for float64 moment matching (normalise the inputs)"
    )
