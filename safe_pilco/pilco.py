"""PILCO: moment-matched long-term prediction and gradient-based policy search."""

from __future__ import annotations

import copy
import logging
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from . import progress
from ._validation import as_tensor, check_gaussian
from .errors import NumericalError
from .models.mgpr import MGPR, FitResult
from .moments.fused_step import controller_rollout, controller_step
from .moments.se import SETerms, se_moment_match_factor
from .optim import Evaluate, Evaluation, minimize_lbfgs
from .policy.controllers import Controller, MomentFn
from .policy.costs import Cost
from .policy.features import StateFeatures, select

logger = logging.getLogger(__name__)


def propagate_step(
    mean: Tensor,
    cov: Tensor,
    controller_moments: MomentFn,
    model_terms: SETerms,
    features: StateFeatures | None = None,
) -> tuple[Tensor, Tensor]:
    """One step of PILCO's state propagation ``N(m_{t-1}, S_{t-1}) -> N(m_t, S_t)``.

    Args:
        mean: ``(..., D)``, cov: ``(..., D, D)`` state distribution at ``t - 1``.
        controller_moments: the controller's prepared :meth:`Controller.moment_matcher`.
        model_terms: the dynamics GP's :class:`SETerms` (inputs ``z = [φ_model, u]``, targets
            ``Δ = x' - x``).
        features: which features of the state the controller and the GP read (default: the
            state itself).

    Returns:
        mean ``(..., D)`` and cov ``(..., D, D)`` of ``x_t = x_{t-1} + Δ``.

    Steps:
        1. feature moments ``φ = [x, sin θ, cos θ]`` (identity without angles);
        2. action moments ``μ_u, Σ_u`` and the factor ``C_u`` with ``Cov[φ_pol, u] = Σ_pol C_u``,
           so ``Cov[φ, u] = Cov[φ, φ_pol] C_u``;
        3. joint GP input ``z = [φ_model, u]`` and GP moment matching: ``μ_Δ, Σ_Δ`` and ``C_Δ`` with
           ``Cov[z, Δ] = Σ_z C_Δ``; then ``Cov[x, Δ] = Cov[x, z] C_Δ`` — the exact state rows of
           ``Cov[z, Δ]`` when the GP reads the state itself (no inverse of the joint covariance,
           which is singular under a linear controller), PILCO's linear-Gaussian link otherwise;
        4. ``m_t = m + μ_Δ``, ``S_t = S + Σ_Δ + Cov[x, Δ] + Cov[x, Δ]ᵀ`` (symmetrised, and made
           positive semi-definite by :func:`psd_guard` if round-off broke it).

    With an RBF controller and an SE GP on CPU, steps 1–4 run as one fused C++ operation with a
    hand-derived backward (:func:`~safe_pilco.moments.fused_step.fused_propagate_step`); this
    composed path is the reference it is tested against and the fallback everywhere else.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import LinearController
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # GP inputs [x, u]
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]) + 0.1 * Z[:, 1:], lengthscales=[[1.0, 1.0]],
        ...           signal_variance=0.1, noise_variance=0.01)
        >>> ctrl = LinearController(1, 1, weight=[[-0.5]])  # u = -x/2, no squash
        >>> m, S = torch.tensor([0.5], dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
        >>> with settings.kernel("torch"):  # the composed path (no C++ kernel build)
        ...     m1, S1 = propagate_step(m, S, ctrl.moment_matcher(), gp.posterior_terms())
        >>> mu, var = gp.predict(torch.tensor([[0.5, -0.25]], dtype=torch.float64))
        >>> # a point mass x = 0.5 moves to N(x + μ_Δ(z), σ²_Δ(z)) at z = [0.5, -0.25]
        >>> bool(torch.allclose(m1, m + mu[0])), bool(torch.allclose(S1, var))
        (True, True)
    """
    # RBF network + SE GP: one fused operation where it applies (and the kernel setting allows)
    fused = controller_step(controller_moments, mean, cov, model_terms, features)
    if fused is not None:
        m_next, s_next, bad = fused
        return m_next, psd_guard(s_next) if bool(bad.any()) else s_next
    if features is None or features.is_identity:
        m_u, s_u, c_u = controller_moments(mean, cov)
        c_xu = torch.matmul(cov, c_u)
        joint_mean = torch.cat([mean, m_u], dim=-1)
        joint_cov = torch.cat(
            [torch.cat([cov, c_xu], dim=-1), torch.cat([c_xu.transpose(-1, -2), s_u], dim=-1)],
            dim=-2,
        )
        m_d, s_d, c_d = se_moment_match_factor(joint_mean, joint_cov, model_terms)
        c_xd = torch.matmul(joint_cov[..., : mean.shape[-1], :], c_d)
    else:
        pol, mod = list(features.policy_dims), list(features.model_dims)  # type: ignore[arg-type]
        m_phi, s_phi, c_x_phi = features.moments(mean, cov)
        m_pol, s_pol = select(m_phi, s_phi, pol)
        m_u, s_u, c_u = controller_moments(m_pol, s_pol)
        c_phi_u = torch.matmul(s_phi[..., :, pol], c_u)  # Cov[φ, u]
        m_mod, s_mod = select(m_phi, s_phi, mod)
        c_mod_u = c_phi_u[..., mod, :]
        joint_mean = torch.cat([m_mod, m_u], dim=-1)
        joint_cov = torch.cat(
            [
                torch.cat([s_mod, c_mod_u], dim=-1),
                torch.cat([c_mod_u.transpose(-1, -2), s_u], dim=-1),
            ],
            dim=-2,
        )
        m_d, s_d, c_d = se_moment_match_factor(joint_mean, joint_cov, model_terms)
        c_xz = torch.cat(
            [c_x_phi[..., :, mod], torch.matmul(c_x_phi[..., :, pol], c_u)], dim=-1
        )  # Cov[x, z]
        c_xd = torch.matmul(c_xz, c_d)
    return mean + m_d, psd_guard(cov + s_d + c_xd + c_xd.transpose(-1, -2))


#: Negative eigenvalues larger than this fraction of ``max|eig|`` are reported when clipped
#: (smaller ones are round-off of a singular covariance and are clipped silently).
PSD_WARN_RTOL = 1e-10
#: Negative eigenvalues beyond this fraction of ``max|eig|`` are not round-off: NumericalError.
PSD_CLIP_RTOL = 1e-6


def psd_guard(cov: Tensor, name: str = "propagated state covariance") -> Tensor:
    """Symmetrised ``cov: (..., D, D)``, with negative eigenvalues clipped to 0 where needed.

    ``C = ½ (cov + covᵀ)`` always. Only when ``C`` has no Cholesky factor (singular or, through
    round-off, indefinite) the eigen-decomposition ``C = V diag(λ) Vᵀ`` is taken and
    ``C + V diag(max(-λ, 0)) Vᵀ`` returned, the nearest PSD matrix in the Frobenius norm. The
    correction is treated as a constant for autograd (the gradient of the result is that of
    ``C``), so the guard is differentiable and cheap: one ``cholesky_ex`` per call when nothing
    is wrong. A :class:`RuntimeWarning` reports clipped eigenvalues below
    ``-PSD_WARN_RTOL · max|λ|``; below ``-PSD_CLIP_RTOL · max|λ|`` the matrix is not a round-off
    victim and :class:`NumericalError` is raised. Non-finite input is returned symmetrised (the
    caller reports it).

    Example:
        >>> import torch, warnings
        >>> psd_guard(torch.tensor([[1.0, 2.0], [0.0, 1.0]], dtype=torch.float64)).tolist()  # ½ (C + Cᵀ)
        [[1.0, 1.0], [1.0, 1.0]]
        >>> C = torch.tensor([[1.0, 1.0], [1.0, 1.0 - 1e-9]], dtype=torch.float64)  # λ_min ≈ -5e-10
        >>> with warnings.catch_warnings(record=True):
        ...     warnings.simplefilter("always")
        ...     fixed = psd_guard(C)
        >>> bool(torch.linalg.eigvalsh(fixed).min() > -1e-15)
        True
        >>> psd_guard(torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64)), "S")
        Traceback (most recent call last):
        ...
        safe_pilco.errors.NumericalError: S: not positive semi-definite beyond round-off (smallest eigenvalue -1 = -1 x max|eigenvalue|)
    """
    sym = 0.5 * (cov + cov.transpose(-1, -2))
    with torch.no_grad():
        plain = sym.detach()
        if not bool(torch.isfinite(plain).all()):
            return sym
        _, info = torch.linalg.cholesky_ex(plain)
        if not bool((info > 0).any()):
            return sym
        eig, vec = torch.linalg.eigh(plain)
        neg = (-eig).clamp_min(0.0)
        if not bool((neg > 0).any()):
            return sym
        correction = torch.matmul(vec * neg[..., None, :], vec.transpose(-1, -2))
        relative = neg.amax(-1) / eig.abs().amax(-1).clamp_min(torch.finfo(eig.dtype).tiny)
    worst = float(relative.max())
    if worst > PSD_CLIP_RTOL:
        raise NumericalError(
            f"{name}: not positive semi-definite beyond round-off (smallest eigenvalue "
            f"{-float(neg.max()):.3g} = -{worst:.3g} x max|eigenvalue|)"
        )
    if worst > PSD_WARN_RTOL:
        warnings.warn(
            f"{name}: clipped negative eigenvalues (it was not positive semi-definite), "
            f"the largest {float(neg.max()):.3g} = {worst:.3g} x max|eigenvalue|",
            RuntimeWarning,
            stacklevel=3,
        )
    return sym + correction


@dataclass
class PolicyResult:
    """Outcome of :meth:`PILCO.optimize_policy`.

    Attributes:
        expected_cost: objective of the kept restart (expected cost summed over the horizon,
            averaged over the initial distributions).
        restart_costs: final objective of every restart (``inf`` for a failed one).
        best_restart: index of the kept restart.
        evaluations: objective/gradient evaluations over all restarts (line searches included).
        seconds: wall time of the search.
        messages: the numerical problems met, one per restart that had any.

    Example:
        >>> print(PolicyResult(0.25, [0.25, float("inf")], 0, 12, 0.5))
        policy search: expected cost 0.2500 (restart 0 of [0.2500, inf]), 12 evaluations, 0.5 s
    """

    expected_cost: float
    restart_costs: list[float]
    best_restart: int
    evaluations: int
    seconds: float
    messages: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        costs = ", ".join(f"{c:.4f}" for c in self.restart_costs)
        return (
            f"policy search: expected cost {self.expected_cost:.4f} (restart {self.best_restart} "
            f"of [{costs}]), {self.evaluations} evaluations, {self.seconds:.1f} s"
        )


class PILCO:
    """PILCO (Deisenroth & Rasmussen 2011) on a learned GP dynamics model.

    The model maps ``x̃ = [x, u]`` (``E = D + F`` inputs) to ``Δ = x_t - x_{t-1}`` (``D``
    outputs). ``expected_cost`` is ``J = Σ_{t=1..T} γ^{t-1} E[c(x_t)]`` (the initial state is
    not charged; ``γ = discount``, 1 by default).

    Args:
        model: the dynamics GP (:class:`~safe_pilco.models.MGPR`).
        controller: a :class:`~safe_pilco.policy.controllers.Controller` with ``D`` states, ``F`` actions.
        cost: a :class:`~safe_pilco.policy.costs.Cost` on the ``D``-dim state.
        horizon: ``T >= 1`` prediction steps.
        initial_mean: ``(..., D)`` mean(s) of the initial state distribution(s).
        initial_cov: ``(..., D, D)`` covariance(s); leading dims broadcast with ``initial_mean``.
        discount: ``γ ∈ (0, 1]``.
        features: :class:`~safe_pilco.policy.features.StateFeatures` of the ``D``-dim state (angles as
            sin/cos); default: controller and model read the state itself.

    Without ``features`` the controller has ``D`` inputs and the model ``D + F``; with them,
    ``len(policy_dims)`` and ``len(model_dims) + F``.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import LinearController
        >>> from safe_pilco.policy.costs import SaturatingCost
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # n = 10 inputs [x, u]
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]) + 0.1 * Z[:, 1:], lengthscales=[[1.0, 1.0]],
        ...           signal_variance=0.1, noise_variance=0.01)
        >>> ctrl = LinearController(1, 1, weight=[[-0.5]])  # D = F = 1
        >>> cost = SaturatingCost(torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
        >>> m0, S0 = torch.tensor([0.5], dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
        >>> pilco = PILCO(gp, ctrl, cost, horizon=4, initial_mean=m0, initial_cov=S0)
        >>> with settings.kernel("torch"):
        ...     means, covs = pilco.propagate()
        ...     J = pilco.expected_cost()
        >>> tuple(means.shape), tuple(covs.shape)  # (T+1, D), (T+1, D, D)
        ((5, 1), (5, 1, 1))
        >>> mu, var = gp.predict(torch.tensor([[0.5, -0.25]], dtype=torch.float64))  # z_0 = [m_0, -m_0/2]
        >>> bool(torch.allclose(means[1], m0 + mu[0])), bool(torch.allclose(covs[1], var))
        (True, True)
        >>> J.shape, bool(torch.isfinite(J)), 0 < J.item() < 4  # 4 steps of a cost in [0, 1]
        (torch.Size([]), True, True)
        >>> PILCO(gp, ctrl, cost, horizon=0, initial_mean=m0, initial_cov=S0)
        Traceback (most recent call last):
        ...
        ValueError: horizon: expected an integer >= 1, got 0
    """

    def __init__(
        self,
        model: MGPR,
        controller: Controller,
        cost: Cost,
        horizon: int,
        initial_mean: Tensor,
        initial_cov: Tensor,
        *,
        discount: float = 1.0,
        features: StateFeatures | None = None,
    ) -> None:
        F = controller.action_dim
        if features is None:
            features = StateFeatures.identity(controller.state_dim)
        D = features.state_dim
        n_pol, n_mod = len(features.policy_dims), len(features.model_dims)  # type: ignore[arg-type]
        if controller.state_dim != n_pol:
            raise ValueError(
                f"controller: expected state_dim {n_pol} (the policy features), got "
                f"{controller.state_dim}"
            )
        if model.input_dim != n_mod + F or model.output_dim != D:
            raise ValueError(
                f"model: expected inputs [features, u] of size {n_mod} + {F} = {n_mod + F} and {D} "
                f"outputs (state increments) for a {D}-dim state and action_dim={F}; got "
                f"input_dim={model.input_dim}, output_dim={model.output_dim}"
            )
        self.features = features
        ctrl_dtype = next(controller.parameters()).dtype
        if ctrl_dtype != model.X.dtype:
            raise ValueError(
                f"controller: parameters are {ctrl_dtype} but the model's data are "
                f"{model.X.dtype}; expected the same dtype"
            )
        if cost.state_dim != D:
            raise ValueError(f"cost: expected state_dim {D}, got {cost.state_dim}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: expected an integer >= 1, got {horizon}")
        if not (0.0 < discount <= 1.0):
            raise ValueError(f"discount: expected 0 < discount <= 1, got {discount}")
        self.model, self.controller, self.cost = model, controller, cost
        self.horizon = int(horizon)
        self.discount = float(discount)
        self.set_initial_state(initial_mean, initial_cov)

    def set_initial_state(self, initial_mean: Tensor, initial_cov: Tensor) -> None:
        """Set the initial state distribution(s): ``(..., D)`` and ``(..., D, D)``."""
        D = self.features.state_dim
        dtype, device = self.model.X.dtype, self.model.X.device
        mean = as_tensor(initial_mean, "initial_mean", dtype=dtype, device=device)
        cov = as_tensor(initial_cov, "initial_cov", dtype=dtype, device=device)
        check_gaussian(mean, cov, D, "initial_mean", "initial_cov")
        mean, cov = torch.broadcast_tensors(mean[..., None], cov)
        self.initial_mean, self.initial_cov = mean[..., 0].clone(), cov.clone()

    # ---------------------------------------------------------------------------- prediction
    def propagated_initial_state(self) -> tuple[Tensor, Tensor]:
        """The initial distributions as :meth:`propagate` starts from them: ``(..., D)``,
        ``(..., D, D)``, and with a batch of ``R`` controllers every one from every initial
        distribution, ``(R, ..., D)`` and ``(R, ..., D, D)`` (expanded views)."""
        mean, cov = self.initial_mean, self.initial_cov
        R = self.controller.batch_size
        if R is not None:
            mean, cov = mean.expand(R, *mean.shape), cov.expand(R, *cov.shape)
        return mean, cov

    def propagate(self, horizon: int | None = None) -> tuple[Tensor, Tensor]:
        """Moment-matched state distributions over the horizon.

        Returns:
            means ``(..., T+1, D)`` and covs ``(..., T+1, D, D)`` for ``t = 0..T`` (index 0 is the
            initial distribution); with a batch of ``R`` controllers (:meth:`Controller.batched`)
            ``(R, ..., T+1, D)`` and ``(R, ..., T+1, D, D)``. Raises :class:`NumericalError` if the
            prediction is not finite.

        Where :func:`~safe_pilco.moments.fused_step.fused_rollout` applies (an RBF controller,
        an SE GP, CPU; with or without state features) the ``T`` steps are one C++ operation and
        one autograd node; otherwise, or when a step's covariance needed :func:`psd_guard`, they
        are :func:`propagate_step` in a loop.
        """
        steps = self.horizon if horizon is None else int(horizon)
        try:
            controller_moments = self.controller.moment_matcher()
        except torch.linalg.LinAlgError as exc:
            raise NumericalError(f"PILCO.propagate: the controller failed: {exc}") from exc
        model_terms = self.model.posterior_terms()
        mean, cov = self.propagated_initial_state()
        fast = self._fused_rollout(mean, cov, controller_moments, model_terms, steps)
        if fast is not None:
            return fast
        means, covs = [mean], [cov]
        for t in range(steps):
            try:
                mean, cov = propagate_step(
                    mean, cov, controller_moments, model_terms, self.features
                )
            except torch.linalg.LinAlgError as exc:
                raise NumericalError(f"PILCO.propagate: step {t + 1} failed: {exc}") from exc
            means.append(mean)
            covs.append(cov)
        means_t, covs_t = torch.stack(means, dim=-2), torch.stack(covs, dim=-3)
        if not (bool(torch.isfinite(means_t).all()) and bool(torch.isfinite(covs_t).all())):
            raise NumericalError(
                "PILCO.propagate: the predicted state distribution became NaN/inf "
                f"(first bad step {_first_bad_step(means_t, covs_t)})"
            )
        return means_t, covs_t

    def _fused_rollout(
        self,
        mean: Tensor,
        cov: Tensor,
        controller_moments: MomentFn,
        model_terms: SETerms,
        steps: int,
    ) -> tuple[Tensor, Tensor] | None:
        """:meth:`propagate` as one fused operation
        (:func:`~safe_pilco.moments.fused_step.fused_rollout`) where it applies: an RBF
        controller, an SE GP, CPU float32/float64 and the kernel setting
        (:mod:`safe_pilco.settings`) not ``"torch"``, with the kernel built. ``None``
        otherwise, and also when a step's covariance needed :func:`psd_guard` (the per-step
        path then redoes the propagation and applies it)."""
        try:
            out = controller_rollout(
                controller_moments, mean, cov, model_terms, steps, self.features
            )
        except torch.linalg.LinAlgError as exc:
            raise NumericalError(f"PILCO.propagate: {exc}") from exc
        if out is None:
            return None
        means_t, covs_t, bad = out
        if bool(bad.any()):
            return None
        if not (bool(torch.isfinite(means_t).all()) and bool(torch.isfinite(covs_t).all())):
            raise NumericalError(
                "PILCO.propagate: the predicted state distribution became NaN/inf "
                f"(first bad step {_first_bad_step(means_t, covs_t)})"
            )
        return means_t, covs_t

    def expected_cost(
        self, *, per_step: bool = False, return_variance: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """``J = Σ_{t=1..T} γ^{t-1} E[c(x_t)]`` for each initial distribution: ``(...)``.

        With ``per_step`` the undiscounted ``E[c(x_t)]`` of every step is returned instead,
        ``(..., T)``. With ``return_variance`` also ``Var[c(x_t)]`` per step ``(..., T)`` (the
        per-step variances; the cost's values at different steps are correlated, so they are not
        summed into a variance of ``J``).
        """
        means, covs = self.propagate()
        exp_c, var_c = self.cost.moments(means[..., 1:, :], covs[..., 1:, :, :], return_variance)
        result = exp_c if per_step else self.discounted_sum(exp_c)
        return (result, var_c) if return_variance else result

    def trajectory_cost(self, means: Tensor, covs: Tensor) -> Tensor:
        """``J`` of an already propagated trajectory ``means (..., T+1, D)``, ``covs (..., T+1, D, D)``."""
        exp_c, _ = self.cost.moments(means[..., 1:, :], covs[..., 1:, :, :], False)
        return self.discounted_sum(exp_c)

    def discounted_sum(self, step_costs: Tensor) -> Tensor:
        """``Σ_t γ^{t-1} c_t`` over the last dimension of ``step_costs: (..., T)``."""
        weights = self.discount ** torch.arange(
            step_costs.shape[-1], dtype=step_costs.dtype, device=step_costs.device
        )
        return (step_costs * weights).sum(-1)

    # ------------------------------------------------------------------------------ learning
    def optimize_models(self, **fit_kwargs: object) -> FitResult:
        """Fit the dynamics model's hyperparameters (``MGPR.fit``)."""
        return self.model.fit(**fit_kwargs)  # type: ignore[arg-type]

    def optimize_policy(
        self,
        maxiter: int = 50,
        restarts: int = 1,
        *,
        seed: int | None = None,
        verbose: bool = False,
        objective: Callable[[], Tensor] | None = None,
    ) -> PolicyResult:
        """Minimise the expected cost over the controller's parameters with L-BFGS.

        ``objective`` replaces the default objective (``expected_cost()``), e.g. by a penalised
        one (:class:`~safe_pilco.safety.SafePILCO`); it returns one value per initial distribution
        ``(...)`` (a scalar is fine), averaged here, and may raise :class:`NumericalError`.

        The restarts run one after the other, each its own L-BFGS
        (:func:`~safe_pilco.optim.minimize_lbfgs`: strong-Wolfe line search, at most ``maxiter``
        iterations). Restart 0 starts from the current parameters, later restarts from
        ``controller.randomize()`` (drawn in order from ``seed``).

        The gradient flows through the whole propagation (autograd). The restart with the
        lowest final objective is kept (a copy of its parameters); a restart whose objective or
        gradient becomes NaN/inf is rolled back to its last finite parameters and reported, and
        never returned as a NaN policy. The objective is the expected cost averaged over the
        initial distributions.

        Progress (restart, evaluations, current and best objective, elapsed time; a final line
        with the best objective returned) goes to the reporter of :mod:`safe_pilco.progress`:
        nothing by default; ``with safe_pilco.progress.reporting("auto"):`` around the call
        shows it (live on a terminal, plain lines otherwise), as the ``safe-pilco`` command does.
        """
        if maxiter < 1 or restarts < 1:
            raise ValueError(f"maxiter, restarts: expected >= 1, got {maxiter}, {restarts}")
        start = time.perf_counter()
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        options = {**_POLICY_LBFGS, "max_iter": maxiter}
        controller = self.controller
        names = _trainable_names(controller)
        evaluate = self._evaluator(objective)
        states, runs = [], []
        with progress.task("policy search") as task:  # silent unless a reporter is set
            shown = progress.OptimizerProgress(task, restarts)
            for r in range(restarts):
                if r > 0:
                    controller.randomize(gen)
                run = minimize_lbfgs(
                    [getattr(controller, name).detach() for name in names],
                    evaluate,
                    monitor=shown.monitor(r),
                    **options,
                )
                with torch.no_grad():
                    for name, value in zip(names, run.point, strict=True):
                        getattr(controller, name).copy_(value)
                states.append(copy.deepcopy(controller.state_dict()))
                runs.append(run)
            finite = [run.value for run in runs if math.isfinite(run.value)]
            task.finish(
                restarts=restarts,
                evaluations=sum(run.evaluations for run in runs),
                best_objective=min(finite) if finite else math.inf,
            )
        costs = [run.value for run in runs]
        messages = [
            f"restart {r}: {run.problem} (rolled back to the last finite parameters)"
            for r, run in enumerate(runs)
            if run.problem is not None
        ]
        if verbose:
            for r, cost in enumerate(costs):
                print(f"  policy restart {r}: expected cost {cost:.4f}")
        best = min(range(restarts), key=lambda r: costs[r])
        if not math.isfinite(costs[best]):
            raise NumericalError(
                "PILCO.optimize_policy: every restart failed: " + "; ".join(messages)
            )
        evaluations = sum(run.evaluations for run in runs)
        return self._keep(states[best], best, costs, evaluations, start, messages)

    def _evaluator(self, objective: Callable[[], Tensor] | None) -> Evaluate:
        """:data:`~safe_pilco.optim.Evaluate` of the policy search: the point is written into
        the controller's parameters, and the objective and its gradient taken there."""
        params = [getattr(self.controller, name) for name in _trainable_names(self.controller)]

        def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
            with torch.no_grad():
                for p, value in zip(params, point, strict=True):
                    p.copy_(value)
            value = self._objective_or_none(objective)
            if value is None:
                return None
            if not with_grad:
                return value.detach(), None
            grads = torch.autograd.grad(value, params, allow_unused=True)
            return value.detach(), _zeros_for_unused(grads, params)

        return evaluate

    def _keep(
        self,
        state: dict[str, Tensor],
        best: int,
        costs: list[float],
        evaluations: int,
        start: float,
        messages: list[str],
    ) -> PolicyResult:
        """Load the kept restart's parameters (checked finite) and report the search."""
        self.controller.load_state_dict(state)
        self._check_finite_policy(best, messages)
        result = PolicyResult(
            expected_cost=costs[best],
            restart_costs=costs,
            best_restart=best,
            evaluations=evaluations,
            seconds=time.perf_counter() - start,
            messages=messages,
        )
        logger.info("%s", result)
        return result

    def _check_finite_policy(self, index: int, messages: list[str]) -> None:
        """Never hand back a NaN policy: raise if a kept parameter is not finite."""
        bad = [n for n, p in self.controller.named_parameters() if not bool(p.isfinite().all())]
        if bad:
            raise NumericalError(
                f"PILCO.optimize_policy: the kept restart {index} has non-finite controller "
                f"parameters {bad}; refusing to return a NaN policy ({'; '.join(messages)})"
            )

    def _objective_or_none(self, objective: Callable[[], Tensor] | None = None) -> Tensor | None:
        """The objective averaged over the initial distributions (a scalar), or ``None``: not
        finite, or it could not be evaluated (:class:`NumericalError`, ``LinAlgError``)."""
        try:
            value = objective() if objective is not None else self.expected_cost()
        except (NumericalError, torch.linalg.LinAlgError):
            return None
        value = value.mean()
        return value if bool(torch.isfinite(value)) else None


#: L-BFGS settings of the policy search (``max_iter`` is ``optimize_policy``'s ``maxiter``).
_POLICY_LBFGS = {
    "lr": 1.0,
    "line_search_fn": "strong_wolfe",
    "tolerance_grad": 1e-7,
    "tolerance_change": 1e-10,
    "history_size": 20,
}


def _trainable_names(controller: Controller) -> list[str]:
    return [name for name, p in controller.named_parameters() if p.requires_grad]


def _zeros_for_unused(grads: Sequence[Tensor | None], params: Sequence[Tensor]) -> list[Tensor]:
    return [torch.zeros_like(p) if g is None else g for g, p in zip(grads, params, strict=True)]


def _first_bad_step(means: Tensor, covs: Tensor) -> int:
    bad = ~torch.isfinite(means).all(-1) | ~torch.isfinite(covs).all(-1).all(-1)
    while bad.dim() > 1:
        bad = bad.any(0)
    return int(bad.nonzero()[0, 0]) if bool(bad.any()) else -1
