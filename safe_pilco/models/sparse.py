"""Sparse multi-output GP regression with the FITC approximation (``SparseMGPR``, PILCO's ``gp1``).

FITC (Snelson & Ghahramani 2006; Quiñonero-Candela & Rasmussen 2005). With ``M`` inducing inputs
``Z: (M, E)`` shared by the ``D`` outputs, output ``a`` replaces the prior covariance of the
training values by ``Q_XX + diag(K_XX - Q_XX)`` with ``Q_XX = K_XZ K_ZZ⁻¹ K_ZX``. With
``Λ = diag(K_XX - Q_XX) + σ²_n I`` and ``Σ = (K_ZZ + K_ZX Λ⁻¹ K_XZ)⁻¹`` the predictive of the
latent ``f`` at a test input ``x`` is

* mean ``μ(x) = k(x, Z) β`` with ``β = Σ K_ZX Λ⁻¹ y``,
* variance ``σ²(x) = σ²_f - k(x, Z) (K_ZZ⁻¹ - Σ) k(Z, x)``.

This is the exact GP's form with the training inputs replaced by ``Z``, the weights by ``β`` and
``(K + σ²_n I)⁻¹`` by ``K_ZZ⁻¹ - Σ``. The moment matching of the sparse predictive is therefore
exact with the same formulas (:func:`~safe_pilco.moments.se.se_moment_match` on these
:class:`~safe_pilco.moments.se.SETerms`), at ``O(M²)`` per pair instead of ``O(n²)``. When
``Z = X`` (and no jitter) the FITC predictive equals the exact GP's.

The evidence ``log N(y | 0, Q_XX + Λ)`` is computed in ``O(n M²)`` with Woodbury's identity, in
the Cholesky form ``A = L⁻¹ K_ZX Λ^{-½}`` (``L Lᵀ = K_ZZ``), ``B = I + A Aᵀ``::

    log|Q_XX + Λ| = Σ log Λ_ii + log|B|,   yᵀ(Q_XX + Λ)⁻¹ y = yᵀΛ⁻¹y - ‖L_B⁻¹ A Λ^{-½} y‖².

The inducing inputs are trained jointly with the hyperparameters (shared by all outputs, so the
best restart is chosen for all outputs together) and initialised from a random subset of the data.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .._validation import as_tensor, check_exact_dims, check_finite, check_last_dims
from ..linalg import jittered_cholesky
from ..moments.se import SETerms, se_ard_kernel
from .evidence import fitc_log_evidence
from .mgpr import MGPR

#: Relative diagonal jitter ``jitter · σ²_f`` added to ``K_ZZ`` (inducing inputs may come close).
DEFAULT_JITTER = 1e-8


class SparseMGPR(MGPR):
    """D GPs with SE-ARD kernels under the FITC approximation with shared inducing inputs.

    Args:
        X: ``(n, E)`` training inputs.
        Y: ``(n, D)`` training targets.
        num_inducing: ``M``, the number of inducing inputs drawn from the rows of ``X``
            (``1 <= M <= n``); ignored when ``inducing`` is given.
        inducing: ``(M, E)`` initial inducing inputs.
        lengthscales, signal_variance, noise_variance, noise_floor: as for :class:`MGPR`.
        jitter: relative jitter on the diagonal of ``K_ZZ``.
        seed: seed of the random subset used for the inducing inputs.

    ``predict``, ``moment_match``, ``fit``, ``set_data`` and ``log_marginal_likelihood`` follow
    :class:`MGPR`'s contract (``log_marginal_likelihood`` is the FITC evidence).

    Example:
        >>> import torch
        >>> X = torch.linspace(-2, 2, 6, dtype=torch.float64)[:, None]
        >>> hyp = dict(lengthscales=[0.7], signal_variance=1.0, noise_variance=0.01)
        >>> exact = MGPR(X, torch.sin(X), **hyp)
        >>> fitc = SparseMGPR(X, torch.sin(X), inducing=X, jitter=0.0, **hyp)  # Z = X: exact
        >>> x = torch.tensor([[0.3], [1.7]], dtype=torch.float64)
        >>> all(bool(torch.allclose(a, b)) for a, b in zip(fitc.predict(x), exact.predict(x)))
        True
        >>> bool(torch.allclose(fitc.log_marginal_likelihood(), exact.log_marginal_likelihood()))
        True
        >>> SparseMGPR(X, torch.sin(X), num_inducing=3).inducing.shape  # a subset of the rows of X
        torch.Size([3, 1])
    """

    def __init__(
        self,
        X: Tensor,
        Y: Tensor,
        num_inducing: int | None = None,
        inducing: Tensor | None = None,
        lengthscales: Tensor | None = None,
        signal_variance: Tensor | None = None,
        noise_variance: Tensor | None = None,
        *,
        noise_floor: float = 1e-6,
        jitter: float = DEFAULT_JITTER,
        seed: int | None = 0,
    ) -> None:
        super().__init__(
            X, Y, lengthscales, signal_variance, noise_variance, noise_floor=noise_floor
        )
        if not (jitter >= 0.0 and math.isfinite(jitter)):
            raise ValueError(f"jitter: expected a finite value >= 0, got {jitter}")
        self.jitter = float(jitter)
        if inducing is None:
            if num_inducing is None:
                raise ValueError("num_inducing, inducing: give the number M or the (M, E) inputs")
            if not (isinstance(num_inducing, int) and 1 <= num_inducing <= self.num_data):
                raise ValueError(
                    f"num_inducing: expected an integer in [1, n = {self.num_data}], "
                    f"got {num_inducing!r}"
                )
            gen = torch.Generator().manual_seed(seed) if seed is not None else None
            Z = self._subset(num_inducing, gen)
        else:
            Z = as_tensor(inducing, "inducing", dtype=self._X.dtype, device=self._X.device)
            check_exact_dims(Z, "inducing", (None, self.input_dim), f"(M, {self.input_dim})")
            if Z.shape[0] == 0:
                raise ValueError("inducing: expected at least one inducing input, got shape (0, E)")
            check_finite(Z, "inducing")
        self._inducing = nn.Parameter(Z.detach().clone())

    def _subset(self, size: int, generator: torch.Generator | None) -> Tensor:
        rows = torch.randperm(self.num_data, generator=generator)[:size].to(self._X.device)
        return self._X[rows].clone()

    @property
    def inducing(self) -> Tensor:
        """``(M, E)`` inducing inputs ``Z``."""
        return self._inducing

    @property
    def num_inducing(self) -> int:
        """``M``, the number of inducing inputs."""
        return self._inducing.shape[0]

    # -------------------------------------------------------------------------- FITC algebra
    def _fitc(
        self, log_ell: Tensor, log_sf2: Tensor, raw_noise: Tensor, Z: Tensor, *, name: str
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Shared pieces: ``L: (D, M, M)``, ``L_B: (D, M, M)``, ``c: (D, M)``, ``Λ: (D, n)`` and
        ``yᵀΛ⁻¹y: (D,)`` for the given (possibly differentiable) parameters."""
        inv_ell = (-log_ell).exp()
        sf2 = log_sf2.exp()
        noise = self.noise_floor + raw_noise.exp()
        M = Z.shape[0]
        eye = torch.eye(M, dtype=Z.dtype, device=Z.device)
        k_zz = se_ard_kernel(Z, Z, inv_ell, log_sf2) + (self.jitter * sf2)[:, None, None] * eye
        k_zx = se_ard_kernel(Z, self._X, inv_ell, log_sf2)  # (D, M, n)
        chol_z, _ = jittered_cholesky(k_zz, name=f"{name}: K_ZZ")
        A = torch.linalg.solve_triangular(chol_z, k_zx, upper=False)  # (D, M, n)
        lam = (sf2[:, None] - A.square().sum(-2)).clamp_min(0.0) + noise[:, None]  # (D, n)
        A_scaled = A * lam.rsqrt()[:, None, :]
        B = eye + A_scaled @ A_scaled.transpose(-1, -2)
        chol_b, _ = jittered_cholesky(B, name=f"{name}: I + A Aᵀ")
        y = self._Y.T  # (D, n)
        c = torch.linalg.solve_triangular(
            chol_b, (A_scaled @ (y * lam.rsqrt())[..., None]), upper=False
        ).squeeze(-1)  # (D, M)
        return chol_z, chol_b, c, lam, (y.square() / lam).sum(-1)

    def _log_evidence(
        self, log_ell: Tensor, log_sf2: Tensor, raw_noise: Tensor, Z: Tensor | None = None
    ) -> Tensor:
        """``(D,)`` FITC log evidence ``log N(y_a | 0, Q_XX + Λ_a)``, differentiated by its
        analytic gradient (:func:`~safe_pilco.models.evidence.fitc_log_evidence`)."""
        Z = self._inducing if Z is None else Z
        noise = self.noise_floor + raw_noise.exp()
        return fitc_log_evidence(
            self._X,
            self._Y,
            Z,
            log_ell,
            log_sf2,
            noise,
            self.jitter,
            lambda: self._composed_log_evidence(log_ell, log_sf2, raw_noise, Z),
        )

    def _composed_log_evidence(
        self, log_ell: Tensor, log_sf2: Tensor, raw_noise: Tensor, Z: Tensor
    ) -> Tensor:
        """The FITC log evidence composed of torch operations (autograd differentiates it):
        the path when a factorisation needs the jittered fallback, and the tests' reference."""
        _, chol_b, c, lam, quad = self._fitc(log_ell, log_sf2, raw_noise, Z, name="FITC")
        log_det = lam.log().sum(-1) + 2.0 * chol_b.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        fit_term = -0.5 * (quad - c.square().sum(-1))
        return fit_term - 0.5 * log_det - 0.5 * self.num_data * math.log(2 * math.pi)

    def _factorise(self) -> tuple[SETerms, Tensor]:
        key = self._state_key()
        if self._cache is not None and self._cache_key == key:
            return self._cache
        with torch.no_grad():
            params = [p.detach() for p in self._raw_parameters()]
            chol_z, chol_b, c, _, _ = self._fitc(*params, name="SparseMGPR")
            # β = L⁻ᵀ L_B⁻ᵀ c ; K_ZZ⁻¹ - Σ = L⁻ᵀ (I - B⁻¹) L⁻¹
            beta = torch.linalg.solve_triangular(
                chol_z.transpose(-1, -2),
                torch.linalg.solve_triangular(chol_b.transpose(-1, -2), c[..., None], upper=True),
                upper=True,
            ).squeeze(-1)  # (D, M)
            eye = torch.eye(self.num_inducing, dtype=c.dtype, device=c.device)
            inner = eye - torch.cholesky_inverse(chol_b)
            inv_l = torch.linalg.solve_triangular(chol_z, eye.expand_as(chol_z), upper=False)
            m_mat = inv_l.transpose(-1, -2) @ inner @ inv_l
            m_mat = (0.5 * (m_mat + m_mat.transpose(-1, -2))).contiguous()
            terms = SETerms(
                inputs=params[3].clone(),
                inv_lengthscales=params[0].neg().exp(),
                log_signal_variance=params[1].clone(),
                beta=beta,
                inv_k=m_mat,
            )
        self._cache, self._cache_key = (terms, m_mat), key
        return self._cache

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """FITC predictive of the latent ``f`` at deterministic inputs.

        Args:
            x: ``(..., E)`` test inputs.

        Returns:
            mean: ``(..., D)``; var: ``(..., D)`` (latent, without observation noise).
        """
        x = as_tensor(x, "x", dtype=self._X.dtype, device=self._X.device)
        check_last_dims(x, "x", (self.input_dim,), f"(..., {self.input_dim})")
        check_finite(x, "x")
        terms, m_mat = self._factorise()
        flat = x.reshape(-1, self.input_dim)
        k_star = se_ard_kernel(
            flat, terms.inputs, terms.inv_lengthscales, terms.log_signal_variance
        )
        mean = (k_star * terms.beta[:, None, :]).sum(-1)  # (D, m)
        quad = ((k_star @ m_mat) * k_star).sum(-1)
        var = (terms.log_signal_variance.exp()[:, None] - quad).clamp_min(0.0)
        out_shape = (*x.shape[:-1], self.output_dim)
        return mean.T.reshape(out_shape), var.T.reshape(out_shape)

    # ------------------------------------------------------------------------------ learning
    def _state_key(self) -> tuple:
        z = self._inducing
        return (*super()._state_key(), (z.data_ptr(), z._version, z.shape))

    def _raw_parameters(self) -> list[nn.Parameter]:
        return [*super()._raw_parameters(), self._inducing]

    def _restart_extra_parameters(self, generator: torch.Generator | None) -> list[Tensor]:
        return [self._subset(self.num_inducing, generator)]

    def _keep_best(self, objective: Tensor, candidates: list[list[Tensor]]) -> Tensor:
        """The inducing inputs are shared: keep the restart with the best total objective."""
        best = int(objective.sum(-1).argmin())
        with torch.no_grad():
            for param, value in zip(self._raw_parameters(), candidates[best], strict=True):
                param.copy_(value)
        return torch.full((self.output_dim,), best, dtype=torch.long)
