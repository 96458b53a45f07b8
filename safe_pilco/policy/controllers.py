"""Policies: linear and RBF-network controllers with optional sine saturation.

Each controller maps a state ``x: (..., D)`` to the applied action ``u: (..., F)``
(``__call__``) and propagates a Gaussian state ``N(mean, cov)`` to the moments of the action
(``moment_match``): ``mean_u (..., F)``, ``cov_u (..., F, F)`` and ``cross_cov = Cov[x, u]
(..., D, F)``. Inside the propagation the cross-covariance travels as a factor ``C`` with
``Cov[x, u] = cov @ C`` (:meth:`Controller.moment_matcher`), which lets PILCO chain it through
state features without inverting any covariance; ``C`` is what pilco-matlab's controllers
return as ``inv(s) * cov``. With ``max_action`` set the pre-squash action ``ũ`` is squashed by
``e sin(ũ)`` (``squash="sin"``, PILCO's gSin) or ``e (9 sin ũ + sin 3ũ) / 8`` (``"sat"``,
gSat): the pre-squash action is first matched to a Gaussian (exact for the linear controller,
moment matching for the RBF network) and the squashed moments are then exact for that Gaussian.

Initial parameters are keyword arguments of the constructors (``weight=``/``bias=``;
``centres=``/``targets=``/``lengthscales=``); :meth:`RBFController.from_pilco_matlab` reads
pilco-matlab's ``policy.p``. The conventions shared with pilco-matlab are in
``docs/porting.md``.
"""

from __future__ import annotations

import abc
import copy
from collections.abc import Callable

import torch
from torch import Tensor, nn

from .._validation import as_tensor, check_finite, check_gaussian, check_last_dims, check_positive
from ..linalg import jittered_cholesky
from ..moments.se import SETerms, se_ard_kernel, se_moment_match_factor
from ..moments.squash import SquashName, squash, squash_moments

MomentFn = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]

#: Noise variance of PILCO's deterministic-GP (RBF) policy: regularises ``(K + σ² I)⁻¹``
#: (pilco-matlab's ``congp`` fixes the noise standard deviation to 0.01 and the signal variance
#: to 1, as here).
RBF_NOISE_VARIANCE = 1e-4


def _initial_tensor(
    value: object, name: str, shape: tuple[int, ...], spec: str, like: Tensor
) -> Tensor:
    """``value`` as a finite tensor of exactly ``shape`` (dtype and device of ``like``), or a
    one-line :class:`ValueError` naming ``name`` and the expected ``spec``."""
    tensor = as_tensor(value, name, dtype=like.dtype, device=like.device)
    if tuple(tensor.shape) != shape:
        raise ValueError(f"{name}: expected shape {spec}, got {tuple(tensor.shape)}")
    check_finite(tensor, name)
    return tensor


def _set_initial(
    param: nn.Parameter, value: object, name: str, shape: tuple[int, ...], spec: str
) -> None:
    """Copy an initial value given to a constructor into ``param`` (nothing when ``None``)."""
    if value is None:
        return
    tensor = _initial_tensor(value, name, shape, spec, param)
    with torch.no_grad():
        param.copy_(tensor)


class Controller(nn.Module, abc.ABC):
    """Base class: a pre-squash map ``ũ(x)`` plus optional saturation to ``|u| <= max_action``.

    A subclass implements :meth:`pre_squash` (``x: (..., D) -> ũ: (..., F)``),
    :meth:`_pre_squash_moments` (the Gaussian moments of ``ũ`` and its factor ``C``) and
    :meth:`randomize`; the base class applies the squashing ``u = g(ũ)`` and its exact moments.

    Args:
        state_dim: ``D``, the number of inputs the controller reads.
        action_dim: ``F``.
        max_action: ``e``, a scalar or ``(F,)`` positive amplitudes (``|u_f| <= e_f``); ``None``
            for no squashing.
        squash: ``"sin"`` (``e sin ũ``) or ``"sat"`` (``e (9 sin ũ + sin 3ũ) / 8``).

    Example:
        >>> import torch
        >>> ctrl = LinearController(1, 1, max_action=2.0, weight=[[10.0]])
        >>> u = ctrl(torch.linspace(-3, 3, 61, dtype=torch.float64)[:, None])
        >>> bool(u.abs().max() <= 2.0)  # |e sin(ũ)| <= e
        True
        >>> m, S = torch.tensor([0.1], dtype=torch.float64), torch.tensor([[0.04]], dtype=torch.float64)
        >>> mean_u, cov_u, cross = ctrl.moment_match(m, S)
        >>> mean_u_, cov_u_, C = ctrl.moment_matcher()(m, S)
        >>> bool(torch.allclose(cross, S @ C))  # Cov[x, u] = S C
        True
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        max_action: float | Tensor | None = None,
        squash: SquashName = "sin",
    ) -> None:
        super().__init__()
        if state_dim < 1 or action_dim < 1:
            raise ValueError(f"state_dim, action_dim: expected >= 1, got {state_dim}, {action_dim}")
        if squash not in ("sin", "sat"):
            raise ValueError(f"squash: expected 'sin' or 'sat', got {squash!r}")
        self.state_dim = int(state_dim)
        self.action_dim = int(action_dim)
        self.squash_kind: SquashName = squash
        if max_action is None:
            self.register_buffer("max_action", None)
        else:
            e = as_tensor(max_action, "max_action")
            if e.dim() == 0:
                e = e.expand(action_dim).clone()
            if e.shape != (action_dim,):
                raise ValueError(
                    f"max_action: expected a scalar or shape ({action_dim},), got {tuple(e.shape)}"
                )
            check_positive(e, "max_action")
            self.register_buffer("max_action", e.to(torch.float64))

    #: ``R`` for a batch of ``R`` controllers (see :meth:`batched`), else ``None``. A batched
    #: controller's parameters carry a leading ``(R,)`` dimension and its inputs a leading ``R``
    #: dimension: ``x: (R, ..., D)``.
    batch_size: int | None = None

    def batched(self, count: int, generator: torch.Generator | None = None) -> Controller:
        """A batch of ``count`` independent copies, propagated together (the fused kernel's
        leading controller dimension, which its tests and ``benchmarks/ab_builds.py`` exercise;
        the policy search optimises one controller): the first with this controller's
        parameters, the others drawn by :meth:`randomize` (in order, from ``generator``)."""
        if self.batch_size is not None:
            raise ValueError("batched: the controller is already a batch")
        if int(count) != count or count < 1:
            raise ValueError(f"count: expected an integer >= 1, got {count}")
        draws = [self.state_dict()]
        scratch = copy.deepcopy(self)
        for _ in range(1, count):
            scratch.randomize(generator)
            draws.append(copy.deepcopy(scratch.state_dict()))
        out = copy.deepcopy(self)
        names = {name for name, _ in self.named_parameters()}
        for name in names:
            stacked = torch.stack([d[name].detach() for d in draws])
            setattr(out, name, nn.Parameter(stacked))
        out.batch_size = int(count)
        return out

    def _aligned(self, param: Tensor, x: Tensor, core_dims: int) -> Tensor:
        """``param`` viewed to broadcast against ``x: (R, ..., core)``: ``(R, 1, ..., *param[1:])``.

        ``core_dims`` is the number of trailing (non-batch) dimensions of ``x``.
        """
        if self.batch_size is None:
            return param
        extra = x.dim() - core_dims - 1
        if extra < 0 or x.shape[0] not in (1, self.batch_size):
            raise ValueError(
                f"x: a batch of {self.batch_size} controllers expects inputs (R = "
                f"{self.batch_size}, ..., {self.state_dim}), got {tuple(x.shape)}"
            )
        return param.reshape(param.shape[0], *([1] * extra), *param.shape[1:])

    @abc.abstractmethod
    def pre_squash(self, x: Tensor) -> Tensor:
        """Unsaturated action ``ũ(x): (..., F)`` for ``x: (..., D)`` (unchecked)."""

    @abc.abstractmethod
    def _pre_squash_moments(self) -> MomentFn:
        """A function ``(mean, cov) -> (mean_ũ, cov_ũ, C)`` with ``Cov[x, ũ] = cov @ C``,
        parameters prepared once."""

    @abc.abstractmethod
    def randomize(self, generator: torch.Generator | None = None) -> None:
        """Draw new parameters as for a fresh restart (from ``generator`` when given)."""

    def forward(self, x: Tensor) -> Tensor:
        """Applied action ``u: (..., F)`` for states ``x: (..., D)``."""
        x = as_tensor(x, "x", dtype=self._dtype())
        check_last_dims(x, "x", (self.state_dim,), f"(..., {self.state_dim})")
        check_finite(x, "x")
        u = self.pre_squash(x)
        if self.max_action is None:
            return u
        return squash(u, self.max_action.to(u), self.squash_kind)

    def moment_matcher(self) -> MomentFn:
        """Unchecked ``(mean, cov) -> (mean_u (..., F), cov_u (..., F, F), C (..., D, F))`` with
        ``Cov[x, u] = cov @ C``, for repeated use in a propagation.

        Parameter-only work (e.g. the RBF network's Cholesky factor) is done once, here.
        """
        pre = self._pre_squash_moments()
        if self.max_action is None:
            return pre
        kind = self.squash_kind

        def matched(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            m_u, s_u, factor = pre(mean, cov)
            m_g, s_g, dgain = squash_moments(m_u, s_u, self.max_action.to(m_u), kind)
            return m_g, s_g, factor * dgain[..., None, :]

        spec = getattr(pre, "se_step_spec", None)
        if spec is not None:  # an SE-ARD network: the fused PILCO step can take it
            matched.se_step_spec = lambda mean: (spec(mean)[0], self.max_action.to(mean), kind)  # type: ignore[attr-defined]
        return matched

    def moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Moments of the applied action for ``x ~ N(mean, cov)``.

        Args:
            mean: ``(..., D)``; cov: ``(..., D, D)`` positive semi-definite.

        Returns:
            mean_u ``(..., F)``, cov_u ``(..., F, F)``, cross_cov ``Cov[x, u]: (..., D, F)``.
        """
        mean = as_tensor(mean, "mean", dtype=self._dtype())
        cov = as_tensor(cov, "cov", dtype=self._dtype())
        check_gaussian(mean, cov, self.state_dim, "mean", "cov")
        mean, cov = torch.broadcast_tensors(mean[..., None], cov)
        mean_u, cov_u, factor = self.moment_matcher()(mean[..., 0], cov)
        return mean_u, cov_u, torch.matmul(cov, factor)

    def _dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype


class LinearController(Controller):
    """The linear policy ``ũ = W x + b`` (pilco-matlab's ``conlin``), optionally squashed.

    With ``W: (F, D)`` and ``b: (F,)`` the pre-squash action of ``x ~ N(m, S)`` is exactly
    Gaussian: ``E[ũ] = W m + b``, ``Cov[ũ] = W S Wᵀ`` and ``Cov[x, ũ] = S Wᵀ`` (the factor of
    :meth:`~Controller.moment_matcher` is ``C = Wᵀ``, pilco-matlab's ``inv(s) * cov``).

    Args:
        state_dim: ``D``, the controller's inputs; action_dim: ``F``.
        max_action, squash: see :class:`Controller`.
        weight: ``(F, D)`` initial ``W`` (pilco-matlab's ``policy.p.w``); default
            ``0.1 · N(0, 1)`` entries drawn from ``generator``.
        bias: ``(F,)`` initial ``b`` (``policy.p.b``); default zero.
        dtype: of the parameters; generator: for the default draws and :meth:`randomize`.

    Example:
        >>> import torch
        >>> W = torch.tensor([[1.0, -2.0]], dtype=torch.float64)
        >>> ctrl = LinearController(2, 1, weight=W, bias=[0.5])
        >>> x = torch.tensor([3.0, 1.0], dtype=torch.float64)
        >>> ctrl(x).tolist()  # 1·3 - 2·1 + 0.5
        [1.5]
        >>> S = torch.diag(torch.tensor([0.1, 0.2], dtype=torch.float64))
        >>> mean_u, cov_u, cross = ctrl.moment_match(x, S)
        >>> round(cov_u.item(), 12)  # W S Wᵀ = 0.1 + 4 · 0.2
        0.9
        >>> LinearController(2, 1, weight=torch.zeros(2, 2))
        Traceback (most recent call last):
        ...
        ValueError: weight: expected shape (F, D) = (1, 2), got (2, 2)
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        max_action: float | Tensor | None = None,
        squash: SquashName = "sin",
        *,
        weight: Tensor | None = None,
        bias: Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(state_dim, action_dim, max_action, squash)
        F, D = self.action_dim, self.state_dim
        self.weight = nn.Parameter(torch.zeros(F, D, dtype=dtype))
        self.bias = nn.Parameter(torch.zeros(F, dtype=dtype))
        self.randomize(generator)
        _set_initial(self.weight, weight, "weight", (F, D), f"(F, D) = ({F}, {D})")
        _set_initial(self.bias, bias, "bias", (F,), f"(F,) = ({F},)")

    def randomize(self, generator: torch.Generator | None = None) -> None:
        """New parameters as for a fresh restart: ``W`` entries ``0.1 · N(0, 1)``, ``b = 0``."""
        with torch.no_grad():
            self.weight.copy_(
                0.1 * torch.randn(self.weight.shape, generator=generator, dtype=self.weight.dtype)
            )
            self.bias.zero_()

    def pre_squash(self, x: Tensor) -> Tensor:
        W = self._aligned(self.weight, x, 1)
        return (W @ x[..., None]).squeeze(-1) + self._aligned(self.bias, x, 1)

    def _pre_squash_moments(self) -> MomentFn:
        def linear(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            W, b = self._aligned(self.weight, mean, 1), self._aligned(self.bias, mean, 1)
            W_t = W.transpose(-1, -2)
            return (
                (W @ mean[..., None]).squeeze(-1) + b,
                W @ cov @ W_t,
                W_t.expand(*mean.shape[:-1], *W_t.shape[-2:]),
            )

        return linear


class RBFController(Controller):
    """PILCO's RBF network: the posterior mean of a deterministic GP with pseudo-data
    (pilco-matlab's ``congp``), optionally squashed.

    ``ũ_f(x) = Σ_i β_fi exp(-½ (x - c_i)ᵀ Λ_f⁻¹ (x - c_i))`` with centres ``c: (N, D)``,
    pseudo-targets ``y: (N, F)``, lengthscales ``ℓ: (F, D)`` (``Λ_f = diag(ℓ_f²)``) and
    ``β_f = (K_f + σ² I)⁻¹ y_f`` (unit signal variance, ``σ² =`` :data:`RBF_NOISE_VARIANCE`).
    The Gaussian moments of ``ũ`` for ``x ~ N(m, S)`` are those of a GP mean
    (:func:`~safe_pilco.moments.se.se_moment_match` without the latent-variance term).

    Args:
        state_dim: ``D``, the controller's inputs; action_dim: ``F``.
        num_basis: ``N``; may be left out when ``centres`` or ``targets`` is given.
        max_action, squash: see :class:`Controller`.
        centres: ``(N, D)`` initial centres (pilco-matlab's ``policy.p.inputs``); default: drawn
            from ``N(initial_mean, initial_cov)``, as in PILCO.
        targets: ``(N, F)`` initial pseudo-targets (``policy.p.targets``); default
            ``0.1 · N(0, 1)``.
        lengthscales: ``(F, D)`` (or ``(D,)``, shared by the actions) positive initial
            lengthscales ``ℓ``; default 1. Stored as ``log_lengthscales``. pilco-matlab keeps
            ``log ℓ`` in the first ``D`` rows of ``policy.p.hyp``: see :meth:`from_pilco_matlab`.
        initial_mean: ``(D,)``; initial_cov: ``(D, D)``: the distribution :meth:`randomize`
            draws centres from (default ``N(0, I)``).
        dtype: of the parameters; generator: for the default draws and :meth:`randomize`.

    Example:
        >>> import math, torch
        >>> ctrl = RBFController(1, 1, centres=[[0.0]], targets=[[2.0]], lengthscales=[0.5])
        >>> ctrl.num_basis
        1
        >>> x = torch.tensor([[0.5]], dtype=torch.float64)
        >>> beta = 2.0 / (1 + RBF_NOISE_VARIANCE)  # (K + σ²)⁻¹ y with K = 1
        >>> abs(ctrl(x).item() - beta * math.exp(-0.5 * (0.5 / 0.5) ** 2)) < 1e-12  # ℓ = 0.5
        True
        >>> RBFController(2, 1, 3, centres=torch.zeros(4, 2))
        Traceback (most recent call last):
        ...
        ValueError: centres: expected shape (N, D) = (3, 2), got (4, 2)
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        num_basis: int | None = None,
        max_action: float | Tensor | None = None,
        squash: SquashName = "sin",
        *,
        centres: Tensor | None = None,
        targets: Tensor | None = None,
        lengthscales: Tensor | None = None,
        initial_mean: Tensor | None = None,
        initial_cov: Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(state_dim, action_dim, max_action, squash)
        if num_basis is None:
            given = centres if centres is not None else targets
            if given is None:
                raise ValueError(
                    "num_basis: expected an integer >= 1 (or centres/targets to take it from), "
                    "got None"
                )
            given = as_tensor(given, "centres" if centres is not None else "targets")
            num_basis = int(given.shape[0]) if given.dim() >= 1 else 0
        if int(num_basis) != num_basis or num_basis < 1:
            raise ValueError(f"num_basis: expected an integer >= 1, got {num_basis}")
        self.num_basis = int(num_basis)
        mean = torch.zeros(state_dim, dtype=dtype) if initial_mean is None else initial_mean
        cov = torch.eye(state_dim, dtype=dtype) if initial_cov is None else initial_cov
        mean = as_tensor(mean, "initial_mean", dtype=dtype)
        cov = as_tensor(cov, "initial_cov", dtype=dtype)
        check_gaussian(mean, cov, state_dim, "initial_mean", "initial_cov")
        if mean.dim() != 1:
            raise ValueError(
                f"initial_mean: expected shape ({state_dim},), got {tuple(mean.shape)}"
            )
        self.register_buffer("initial_mean", mean.clone())
        self.register_buffer("initial_cov", cov.clone())
        N, D, F = self.num_basis, self.state_dim, self.action_dim
        self.centres = nn.Parameter(torch.zeros(N, D, dtype=dtype))
        self.targets = nn.Parameter(torch.zeros(N, F, dtype=dtype))
        self.log_lengthscales = nn.Parameter(torch.zeros(F, D, dtype=dtype))
        self.randomize(generator)
        _set_initial(self.centres, centres, "centres", (N, D), f"(N, D) = ({N}, {D})")
        _set_initial(self.targets, targets, "targets", (N, F), f"(N, F) = ({N}, {F})")
        if lengthscales is not None:
            ell = as_tensor(lengthscales, "lengthscales", dtype=dtype)
            if tuple(ell.shape) == (D,):
                ell = ell.expand(F, D)
            spec = f"(F, D) = ({F}, {D}) or (D,) = ({D},)"
            ell = _initial_tensor(ell, "lengthscales", (F, D), spec, self.log_lengthscales)
            check_positive(ell, "lengthscales")
            with torch.no_grad():
                self.log_lengthscales.copy_(ell.log())

    @classmethod
    def from_pilco_matlab(
        cls,
        inputs: Tensor,
        targets: Tensor,
        hyp: Tensor,
        max_action: float | Tensor | None = None,
        squash: SquashName = "sin",
        **kwargs: object,
    ) -> RBFController:
        """The controller pilco-matlab's ``congp`` computes from ``policy.p``.

        ``inputs: (N, D)`` (``policy.p.inputs``), ``targets: (N, F)`` (``policy.p.targets``),
        ``hyp: (D + 2, F)`` (``policy.p.hyp``, one column per action, ``[log ℓ; log σ_f;
        log σ_n]``; a vector ``(D + 2,)`` when ``F = 1``). As in ``congp``, the last two rows
        are ignored: the signal variance is fixed to 1 and the noise standard deviation to 0.01
        (:data:`RBF_NOISE_VARIANCE` ``= 0.01²``). ``max_action`` is ``policy.maxU``;
        ``conCat(@congp, @gSin, ...)`` is ``squash="sin"`` and ``conCat(@congp, @gSat, ...)``
        ``squash="sat"``. Further keyword arguments go to the constructor.

        Example:
            >>> import torch
            >>> hyp = torch.log(torch.tensor([0.5, 1.0, 0.01], dtype=torch.float64))
            >>> ctrl = RBFController.from_pilco_matlab([[0.0]], [[2.0]], hyp, max_action=3.0)
            >>> ctrl.log_lengthscales.exp().tolist()  # ℓ = exp(hyp[0])
            [[0.5]]
        """
        X = as_tensor(inputs, "inputs")
        Y = as_tensor(targets, "targets", dtype=X.dtype)
        if X.dim() != 2 or Y.dim() != 2 or X.shape[0] != Y.shape[0]:
            raise ValueError(
                f"inputs {tuple(X.shape)}, targets {tuple(Y.shape)}: expected (N, D) and (N, F) "
                "with the same N"
            )
        (N, D), F = X.shape, Y.shape[1]
        h = as_tensor(hyp, "hyp", dtype=X.dtype)
        if h.dim() == 1 and F == 1:
            h = h[:, None]
        if tuple(h.shape) != (D + 2, F):
            raise ValueError(
                f"hyp: expected shape (D + 2, F) = ({D + 2}, {F}) (log lengthscales, log signal "
                f"std, log noise std per action), got {tuple(h.shape)}"
            )
        check_finite(h, "hyp")
        kwargs.setdefault("dtype", X.dtype)
        return cls(
            D,
            F,
            N,
            max_action,
            squash,
            centres=X,
            targets=Y,
            lengthscales=h[:D].T.exp(),
            **kwargs,  # type: ignore[arg-type]
        )

    def randomize(self, generator: torch.Generator | None = None) -> None:
        """New parameters as for a fresh restart: centres from ``N(initial_mean, initial_cov)``,
        targets ``0.1 · N(0, 1)``, lengthscales 1 (pilco-matlab's initialisation)."""
        with torch.no_grad():
            eigval, eigvec = torch.linalg.eigh(self.initial_cov)
            root = eigvec * eigval.clamp_min(0.0).sqrt()
            # draws on the CPU (the generator's device), then moved to the parameters' device
            z = torch.randn(self.centres.shape, generator=generator, dtype=self.centres.dtype)
            self.centres.copy_(self.initial_mean + z.to(root) @ root.T)
            self.targets.copy_(
                0.1 * torch.randn(self.targets.shape, generator=generator, dtype=self.targets.dtype)
            )
            self.log_lengthscales.zero_()

    def _terms(self) -> SETerms:
        """The network as a GP mean; with a batch, every tensor has a leading ``(R,)``."""
        inv_ell = self.log_lengthscales.neg().exp()  # ([R,] F, D)
        log_sf2 = torch.zeros_like(inv_ell[..., 0])
        K = se_ard_kernel(self.centres, self.centres, inv_ell, log_sf2)
        eye = torch.eye(self.num_basis, dtype=K.dtype, device=K.device)
        chol, _ = jittered_cholesky(
            K + RBF_NOISE_VARIANCE * eye, name="RBF controller kernel matrix"
        )
        beta = torch.cholesky_solve(self.targets.transpose(-1, -2)[..., None], chol).squeeze(-1)
        return SETerms(
            inputs=self.centres,
            inv_lengthscales=inv_ell,
            log_signal_variance=log_sf2,
            beta=beta,
            inv_k=None,
        )

    def _terms_for(self, terms: SETerms, x: Tensor) -> SETerms:
        """``terms`` with the batch dimension aligned to ``x: (R, ..., D)`` (unbatched: as is)."""
        if self.batch_size is None:
            return terms
        return SETerms(
            inputs=self._aligned(terms.inputs, x, 1),
            inv_lengthscales=self._aligned(terms.inv_lengthscales, x, 1),
            log_signal_variance=self._aligned(terms.log_signal_variance, x, 1),
            beta=self._aligned(terms.beta, x, 1),
            inv_k=None,
        )

    def pre_squash(self, x: Tensor) -> Tensor:
        terms = self._terms_for(self._terms(), x)
        k = se_ard_kernel(
            x[..., None, :], terms.inputs, terms.inv_lengthscales, terms.log_signal_variance
        )
        return (k[..., 0, :] * terms.beta).sum(-1)

    def _pre_squash_moments(self) -> MomentFn:
        terms = self._terms()
        aligned: dict[int, SETerms] = {}  # by the number of batch dims of the input

        def rbf(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            key = mean.dim()
            if key not in aligned:
                aligned[key] = self._terms_for(terms, mean)
            return se_moment_match_factor(mean, cov, aligned[key])

        def step_spec(mean: Tensor) -> tuple[SETerms, Tensor | None, str | None]:
            key = mean.dim()
            if key not in aligned:
                aligned[key] = self._terms_for(terms, mean)
            return aligned[key], None, None

        #: What :func:`~safe_pilco.moments.fused_step.fused_propagate_step` needs: the network as
        #: a GP mean aligned to the input batch, the saturation amplitude and kind.
        rbf.se_step_spec = step_spec  # type: ignore[attr-defined]
        return rbf
