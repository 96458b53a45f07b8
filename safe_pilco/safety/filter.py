r"""A run-time safety filter: the smallest change of a proposed action that keeps the GP's
one-step prediction inside the constraints with confidence ``1 - δ``.

At a real state ``x`` and a proposed action ``u_p`` (both in raw units) the filter solves the QP

.. math::

    \min_u \; (u - u_p)^\top W (u - u_p) \quad \text{s.t.} \quad
    u_{lo} \le u \le u_{hi}, \qquad
    a_j^\top \big(\mu_0 + J (u - u_p)\big) + z_{1-δ}\, σ_j \le b_j \quad (j = 1..m),

where ``μ_0 = μ(x, u_p)`` is the GP's predicted mean of the next state (at the next decision
time, i.e. after the ``subs`` environment steps the action is held for), ``J = ∂μ/∂u`` its
Jacobian at the proposal (torch autograd), ``σ_j = sqrt(a_jᵀ Σ_0 a_j)`` the predictive standard
deviation along ``a_j`` and ``z_{1-δ} = Φ⁻¹(1 - δ)``. **The predictive covariance ``Σ_0`` is
held fixed at the proposal** (only the mean is linearised in ``u``), which keeps every chance
constraint linear in ``u``. For a Gaussian next state with that mean and covariance, each
constraint then holds with probability at least ``1 - δ`` (per constraint, not jointly).

Each constraint becomes a fixed number of half-spaces ``a^T x <= b`` in raw state units, linearised
at the predicted point (:mod:`~safe_pilco.safety.halfspaces`: a box by its faces, an obstacle by
its supporting half-space, which excludes the whole obstacle and so is conservative).

Fallbacks (never an exception inside :meth:`SafetyFilter.filter`):

1. the proposal already satisfies the action bounds and every linearised chance constraint:
   it is returned unchanged (``status="unchanged"``, ``intervened=False``, no QP is solved);
2. otherwise the hard QP is solved with OSQP (``status="solved"``);
3. if it is infeasible (or OSQP fails), a soft QP with slacks ``s >= 0`` on every chance
   constraint and the penalty ``ρ Σ_j s_j + ε‖s‖²`` (``ρ = slack_penalty``, large) is solved; it
   is always feasible (``status="soft"``, ``slack = max_j s_j``). OSQP solves it first; where
   OSQP stalls on it (it is nearly a linear programme), the same problem is solved by an
   interior-point method (Clarabel, through a DPP cvxpy problem built on first use);
4. if that also fails (or the model evaluation raises), the user's ``backup`` action (a fixed
   action or a function of the state), else the proposal projected onto the action bounds, is
   returned (``status="backup"``; ``message`` says why).

Both QPs are OSQP problems set up once, with a fixed sparsity pattern, and updated in place
(``q``, ``A``'s values, ``l``, ``u``) at every step (:class:`~safe_pilco.safety.qp.InPlaceQP`);
OSQP warm-starts from the previous solution. The GP's one-step prediction in raw units is
:class:`~safe_pilco.models.GPStepModel`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..models import MGPR, GPStepModel
from ..policy.features import StateFeatures
from ..transforms import StateNormalizer
from .constraints import Constraint
from .halfspaces import linearize_constraint, num_halfspaces
from .qp import OSQP_SETTINGS, InPlaceQP, refine_on_active_set

if TYPE_CHECKING:
    from ..experiment.schema import ExperimentConfig

__all__ = [
    "STATUSES",
    "FilterResult",
    "FilteredPolicy",
    "SafetyFilter",
    "filter_from_config",
]

#: Possible values of :attr:`FilterResult.status`, in the order of the fallbacks.
STATUSES = ("unchanged", "solved", "soft", "backup")

#: Weight ε of the quadratic slack term ε‖s‖² of the soft QP (relative to W), beside ρ Σ s.
SOFT_QUADRATIC = 1e-6


# ------------------------------------------------------------------------------ the filter
@dataclass
class FilterResult:
    """Outcome of one :meth:`SafetyFilter.filter` call.

    Attributes:
        action: ``(F,)`` the action to apply (always within the action bounds).
        intervened: the filter changed the proposal (``status != "unchanged"``).
        slack: largest slack of the soft QP (0 unless ``status == "soft"``; ``nan`` for
            ``"backup"``), in the units of the constraints' ``b``.
        status: one of :data:`STATUSES`.
        proposed: ``(F,)`` the proposal as given.
        margin: ``max_j`` of the linearised chance constraint ``aᵀμ + zσ - b`` at ``action``
            (``<= 0``: predicted safe with confidence ``1 - δ``; ``nan`` when unknown).
        seconds: wall time of the call.
        message: why a fallback was taken (empty otherwise).

    Example:
        >>> r = FilterResult(np.array([0.3]), True, 0.0, "solved", np.array([1.0]), margin=0.0)
        >>> r.intervened, STATUSES.index(r.status)
        (True, 1)
    """

    action: np.ndarray
    intervened: bool
    slack: float
    status: str
    proposed: np.ndarray
    margin: float = math.nan
    seconds: float = 0.0
    message: str = ""


class SafetyFilter:
    """Minimal-change safety filter on the GP's one-step chance constraints (module docstring).

    Args:
        model: the GP dynamics model (:class:`~safe_pilco.models.MGPR`) or a
            :class:`~safe_pilco.models.GPStepModel` wrapping it with the loop's normaliser and
            features.
        constraints: state constraints in raw units (``g(x) <= 0`` safe).
        confidence: ``1 - δ`` in ``(0, 1)``, per constraint and step.
        action_bounds: ``(low, high)``, each ``(F,)`` (finite).
        normalizer, features: passed to :class:`~safe_pilco.models.GPStepModel` when ``model``
            is an ``MGPR``.
        weights: ``W``, ``(F,)`` (diagonal) or ``(F, F)`` symmetric positive definite
            (default identity).
        slack_penalty: ``ρ`` of the soft QP (per unit of slack).
        backup: the last-resort action ``(F,)`` or a function ``state -> action`` (default: the
            proposal projected onto the action bounds).
        include_noise: see :class:`~safe_pilco.models.GPStepModel`.
        tolerance: a proposal whose linearised constraints are all ``<= tolerance`` counts as
            safe and is returned unchanged.
        horizon: ``H``, decisions looked ahead with the action held (default 1: the one-step
            filter). ``H > 1`` also constrains the states ``2..H`` decisions ahead under the held
            action (see :meth:`chance_constraints`), so that a fast robot starts braking in time;
            only the first action is applied, and the filter runs again at the next step.

    Example:
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.safety import HalfspaceConstraint, SafetyFilter
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(40, 2, generator=gen, dtype=torch.float64) - 1  # [x, u]
        >>> noise = 0.01 * torch.randn(40, 1, generator=gen, dtype=torch.float64)
        >>> model = MGPR(xu, 0.5 * xu[:, 1:] + noise)  # x' = x + 0.5 u
        >>> _ = model.fit(restarts=1, maxiter=30, seed=0)
        >>> filt = SafetyFilter(model, [HalfspaceConstraint([1.0], 0.2)], 0.95, ([-1.0], [1.0]))
        >>> filt.filter(np.array([0.0]), np.array([-0.5])).status  # x' = -0.25 is safe
        'unchanged'
        >>> result = filt.filter(np.array([0.0]), np.array([1.0]))  # x' = 0.5 is not: x' <= 0.2
        >>> result.status, round(float(result.action[0]), 2), result.intervened
        ('solved', 0.37, True)
    """

    def __init__(
        self,
        model: MGPR | GPStepModel,
        constraints: Sequence[Constraint],
        confidence: float = 0.95,
        action_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
        *,
        normalizer: StateNormalizer | None = None,
        features: StateFeatures | None = None,
        weights: Sequence[float] | np.ndarray | None = None,
        slack_penalty: float = 1e4,
        backup: np.ndarray | Sequence[float] | Callable[[np.ndarray], np.ndarray] | None = None,
        include_noise: bool = True,
        tolerance: float = 0.0,
        horizon: int = 1,
    ) -> None:
        if isinstance(model, GPStepModel):
            self.step_model = model
        elif isinstance(model, MGPR):
            self.step_model = GPStepModel(model, normalizer, features, include_noise=include_noise)
        else:
            raise TypeError(f"model: expected an MGPR or a GPStepModel, got {type(model).__name__}")
        D, F = self.step_model.state_dim, self.step_model.action_dim
        self.state_dim, self.action_dim = D, F
        if not (isinstance(confidence, int | float) and 0.0 < confidence < 1.0):
            raise ValueError(f"confidence: expected 1 - δ in (0, 1), got {confidence!r}")
        self.confidence = float(confidence)
        self.z = NormalDist().inv_cdf(self.confidence)
        if action_bounds is None:
            raise ValueError("action_bounds: expected (low, high) with shapes (F,), got None")
        low = np.asarray(action_bounds[0], dtype=np.float64).reshape(-1)
        high = np.asarray(action_bounds[1], dtype=np.float64).reshape(-1)
        if low.shape != (F,) or high.shape != (F,):
            raise ValueError(
                f"action_bounds: expected low and high of shape ({F},), got {low.shape} and "
                f"{high.shape}"
            )
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()):
            raise ValueError(
                f"action_bounds: expected finite low <= high, got low {low.tolist()}, high "
                f"{high.tolist()}"
            )
        self.low, self.high = low, high
        self.constraints = list(constraints)
        for i, c in enumerate(self.constraints):
            try:
                num_halfspaces(c)
            except TypeError as exc:
                raise TypeError(f"constraints[{i}]: {exc}") from exc
            dims = getattr(c, "dims", range(getattr(c, "state_dim", D)))
            if getattr(c, "state_dim", D) != D or any(not 0 <= d < D for d in dims):
                raise ValueError(
                    f"constraints[{i}]: expected a constraint on a {D}-dimensional state, got {c!r}"
                )
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
        self.horizon = horizon
        self.num_rows = horizon * sum(num_halfspaces(c) for c in self.constraints)
        W = np.eye(F) if weights is None else np.asarray(weights, dtype=np.float64)
        if W.shape == (F,):
            W = np.diag(W)
        if W.shape != (F, F) or not np.isfinite(W).all():
            raise ValueError(f"weights: expected shape ({F},) or ({F}, {F}), got {W.shape}")
        W = 0.5 * (W + W.T)
        if np.linalg.eigvalsh(W).min() <= 0:
            raise ValueError("weights: expected a symmetric positive definite W")
        self.weights = W
        if not (slack_penalty > 0 and math.isfinite(slack_penalty)):
            raise ValueError(f"slack_penalty: expected a finite value > 0, got {slack_penalty!r}")
        self.slack_penalty = float(slack_penalty)
        if backup is not None and not callable(backup):
            backup = np.asarray(backup, dtype=np.float64).reshape(-1)
            if backup.shape != (F,):
                raise ValueError(f"backup: expected shape ({F},), got {backup.shape}")
        self.backup = backup
        if not tolerance >= 0:
            raise ValueError(f"tolerance: expected >= 0, got {tolerance!r}")
        self.tolerance = float(tolerance)
        m = self.num_rows
        # hard QP in u: rows [I; G]
        mask = np.vstack([np.eye(F, dtype=bool), np.ones((m, F), dtype=bool)])
        self._hard = InPlaceQP(2.0 * W, mask, **OSQP_SETTINGS)
        # soft QP in (u, s): rows [I 0; G -I; 0 I]
        eps = SOFT_QUADRATIC * float(np.abs(W).max())
        P_soft = np.zeros((F + m, F + m))
        P_soft[:F, :F] = 2.0 * W
        P_soft[F:, F:] = 2.0 * eps * np.eye(m)
        mask_soft = np.zeros((F + 2 * m, F + m), dtype=bool)
        mask_soft[:F, :F] = np.eye(F, dtype=bool)
        mask_soft[F : F + m, :F] = True
        mask_soft[F : F + m, F:] = np.eye(m, dtype=bool)
        mask_soft[F + m :, F:] = np.eye(m, dtype=bool)
        # the soft QP is always feasible; its slack penalty makes OSQP converge slowly, so it
        # runs at looser tolerances and accepts "solved inaccurate"
        soft_settings = {**OSQP_SETTINGS, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 2000}
        self._soft = InPlaceQP(P_soft, mask_soft, accept_inaccurate=True, **soft_settings)
        self._soft_eps = eps
        self._cvx: tuple | None = None

    # --------------------------------------------------------------------------- pieces
    def chance_constraints(
        self, state: np.ndarray, proposed: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The linearised chance constraints ``G u <= h`` at ``(state, proposed)``.

        The nominal states ``x̄_k`` (``k = 1..H``, ``H = horizon``) follow the GP mean with the
        proposal held, ``x̄_{k+1} = μ(x̄_k, u_p)``; their sensitivities ``J_k = ∂x̄_k/∂u`` and
        covariances ``Σ_k`` are propagated by linearisation (``A_k = ∂μ/∂x``, ``B_k = ∂μ/∂u`` at
        ``(x̄_k, u_p)``; ``J_1 = B_0``, ``J_{k+1} = A_k J_k + B_k``; ``Σ_1 = diag(var_0)``,
        ``Σ_{k+1} = A_k Σ_k A_kᵀ + diag(var_k)``, all held fixed at the proposal). For
        ``H = 1`` this is the one-step prediction ``μ_0 = μ(x, u_p)``, ``J = ∂μ/∂u`` and
        ``Σ_0 = diag(var(x, u_p))`` of the module docstring. Each constraint is linearised at
        each ``x̄_k`` (``A x <= b``) and gives the rows ``G = A J_k``,
        ``h = b - A x̄_k + A J_k u_p - z σ`` with ``σ_j = sqrt(A_j Σ_k A_jᵀ)``.

        Returns ``G: (m, F)``, ``h: (m,)`` with ``m = horizon · Σ num_halfspaces``.
        """
        H, D, F = self.horizon, self.state_dim, self.action_dim
        u = torch.as_tensor(proposed, dtype=torch.float64)
        xs = [torch.as_tensor(state, dtype=torch.float64)]
        for _ in range(H - 1):
            xs.append(self.step_model.predict(xs[-1], u)[0])
        X = torch.stack(xs)  # (H, D): the points x̄_0..x̄_{H-1} at which the GP is linearised
        mean, var, jx, ju = self.step_model.linearize(X, u.expand(H, F))
        mean, var, jx, ju = mean.numpy(), var.numpy(), jx.numpy(), ju.numpy()
        rows_G, rows_h = [], []
        J = np.zeros((D, F))
        S = np.zeros((D, D))
        for k in range(H):
            J = jx[k] @ J + ju[k]
            S = jx[k] @ S @ jx[k].T + np.diag(var[k])
            mu = mean[k]
            for c in self.constraints:
                A, b = linearize_constraint(c, mu, fallback=state)
                G = A @ J
                sigma = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", A, S, A), 0.0))
                with np.errstate(invalid="ignore"):
                    h = b - A @ mu + G @ proposed - self.z * sigma
                rows_G.append(G)
                rows_h.append(np.where(np.isfinite(b), h, np.inf))
        if not rows_G:
            return np.zeros((0, F)), np.zeros(0)
        return np.vstack(rows_G), np.concatenate(rows_h)

    def solve_qp(
        self, proposed: np.ndarray, G: np.ndarray, h: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """Solve the hard QP, else the soft QP, for ``G u <= h`` (without the fast path).

        Returns ``(action or None, slack or None, "solved" | "soft" | OSQP's status)``.
        """
        F, m = self.action_dim, self.num_rows
        # hard QP rows scaled to unit norm: OSQP's tolerances then hold in units of u (the soft
        # QP keeps the rows unscaled: its slacks are in the units of b)
        norms = np.linalg.norm(G, axis=1)
        scale = np.where(norms > 1e-12, 1.0 / np.where(norms > 1e-12, norms, 1.0), 1.0)
        Wup = self.weights @ proposed
        A_hard = np.vstack([np.eye(F), G * scale[:, None]])
        lo = np.concatenate([self.low, np.full(m, -np.inf)])
        hi = np.concatenate([self.high, h * scale])
        u, status = self._hard.solve(-2.0 * Wup, A_hard, lo, hi)
        if u is not None:
            u = refine_on_active_set(
                u, self._hard.last_dual, self.weights, proposed, A_hard, lo, hi
            )
        if u is not None and bool(np.all(G @ u <= h + 1e-6 * (1 + np.abs(h)))):
            return np.clip(u, self.low, self.high), np.zeros(m), "solved"
        q = np.concatenate([-2.0 * Wup, np.full(m, self.slack_penalty)])
        A_soft = np.zeros((F + 2 * m, F + m))
        A_soft[:F, :F] = np.eye(F)
        A_soft[F : F + m, :F] = G
        A_soft[F : F + m, F:] = -np.eye(m)
        A_soft[F + m :, F:] = np.eye(m)
        lo = np.concatenate([self.low, np.full(m, -np.inf), np.zeros(m)])
        hi = np.concatenate([self.high, h, np.full(m, np.inf)])
        v, soft_status = self._soft.solve(q, A_soft, lo, hi)
        if v is not None:
            slack = np.maximum(v[F:], 0.0)
            return np.clip(v[:F], self.low, self.high), slack, "soft"
        # OSQP (first order) can stall on this nearly-linear programme: solve the same soft QP
        # with an interior-point method (Clarabel through a DPP cvxpy problem built once)
        u_ip, s_ip, ip_status = self._soft_interior_point(proposed, G, h)
        if u_ip is not None and s_ip is not None:
            return np.clip(u_ip, self.low, self.high), np.maximum(s_ip, 0.0), "soft"
        return None, None, f"hard QP: {status}; soft QP: {soft_status}; {ip_status}"

    def _soft_interior_point(
        self, proposed: np.ndarray, G: np.ndarray, h: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        import cvxpy as cp

        F, m = self.action_dim, self.num_rows
        if self._cvx is None:
            u, s = cp.Variable(F), cp.Variable(m)
            G_p, h_p, p_p = cp.Parameter((m, F)), cp.Parameter(m), cp.Parameter(F)
            L = np.linalg.cholesky(self.weights)
            objective = cp.sum_squares(L.T @ (u - p_p)) + self.slack_penalty * cp.sum(s)
            objective = objective + self._soft_eps * cp.sum_squares(s)
            rows = [G_p @ u - s <= h_p, s >= 0, u >= self.low, u <= self.high]
            problem = cp.Problem(cp.Minimize(objective), rows)
            if not problem.is_dpp():  # pragma: no cover - the construction above is DPP
                raise AssertionError("the soft QP is not DPP")
            self._cvx = (problem, u, s, G_p, h_p, p_p)
        problem, u, s, G_p, h_p, p_p = self._cvx
        G_p.value, p_p.value = G, proposed
        h_p.value = np.where(np.isfinite(h), h, 1e12)
        try:
            problem.solve(solver="CLARABEL")
        except Exception as exc:
            return None, None, f"interior point: {type(exc).__name__}: {exc}"
        if problem.status in ("optimal", "optimal_inaccurate") and u.value is not None:
            return np.asarray(u.value, dtype=np.float64), np.asarray(s.value), problem.status
        return None, None, f"interior point: {problem.status}"

    def _backup(self, state: np.ndarray, proposed: np.ndarray) -> np.ndarray:
        if self.backup is None:
            action = proposed
        elif callable(self.backup):
            action = np.asarray(self.backup(state), dtype=np.float64).reshape(-1)
        else:
            action = self.backup
        if action.shape != (self.action_dim,) or not np.isfinite(action).all():
            action = np.zeros(self.action_dim)
        return np.clip(action, self.low, self.high)

    # --------------------------------------------------------------------------- the call
    def filter(self, state: np.ndarray, proposed_action: np.ndarray) -> FilterResult:
        """The safe action closest to ``proposed_action`` at ``state`` (both raw, ``(D,)``, ``(F,)``).

        Raises :class:`ValueError` only for wrongly shaped arguments; every numerical or solver
        failure is handled by the documented fallbacks and reported in the result.
        """
        t0 = time.perf_counter()
        x = np.asarray(state, dtype=np.float64).reshape(-1)
        p = np.asarray(proposed_action, dtype=np.float64).reshape(-1)
        if x.shape != (self.state_dim,):
            raise ValueError(f"state: expected shape ({self.state_dim},), got {x.shape}")
        if p.shape != (self.action_dim,):
            raise ValueError(f"proposed_action: expected shape ({self.action_dim},), got {p.shape}")

        def done(
            action: np.ndarray, status: str, slack: float, margin: float, msg: str = ""
        ) -> FilterResult:
            return FilterResult(
                action=action,
                intervened=status != "unchanged",
                slack=slack,
                status=status,
                proposed=p.copy(),
                margin=margin,
                seconds=time.perf_counter() - t0,
                message=msg,
            )

        try:
            if not (np.isfinite(x).all() and np.isfinite(p).all()):
                raise ValueError("non-finite state or proposed action")
            p_in = np.clip(p, self.low, self.high)
            G, h = self.chance_constraints(x, p_in)
            if not (np.isfinite(G).all() and not np.isnan(h).any()):
                raise ValueError("non-finite linearised constraints")
            margin_p = float((G @ p_in - h).max()) if len(h) else -math.inf
            if bool(np.array_equal(p_in, p)) and margin_p <= self.tolerance:
                return done(p.copy(), "unchanged", 0.0, margin_p)
            u, slack, status = self.solve_qp(p, G, h)
            if u is None or slack is None:
                action = self._backup(x, p)
                return done(action, "backup", math.nan, _margin(G, h, action), status)
            return done(u, status, float(slack.max(initial=0.0)), _margin(G, h, u))
        except Exception as exc:  # never raise in the control loop
            try:
                action = self._backup(x, p if np.isfinite(p).all() else np.zeros_like(p))
            except Exception:
                action = np.clip(np.zeros(self.action_dim), self.low, self.high)
            return done(action, "backup", math.nan, math.nan, f"{type(exc).__name__}: {exc}")

    __call__ = filter


def _margin(G: np.ndarray, h: np.ndarray, u: np.ndarray) -> float:
    return float((G @ u - h).max()) if len(h) else -math.inf


# ------------------------------------------------------------------------ policy wrapper
@dataclass
class FilteredPolicy:
    """``state -> action`` of ``policy`` passed through ``safety_filter``, with a log.

    Works around any policy: a learned controller
    (:func:`safe_pilco.experiment.rollout.controller_policy`), the random policy of the initial
    rollouts, or a user's function. One instance per episode: :attr:`results` holds one
    :class:`FilterResult` per call, :meth:`arrays` the per-step arrays saved in a run's
    ``episodes/NNN.npz``.

    Example:
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.safety import FilteredPolicy, HalfspaceConstraint, SafetyFilter
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(40, 2, generator=gen, dtype=torch.float64) - 1
        >>> filt = SafetyFilter(MGPR(xu, 0.5 * xu[:, 1:]), [HalfspaceConstraint([1.0], 0.5)], 0.95, ([-1.0], [1.0]))
        >>> policy = FilteredPolicy(lambda state: np.array([-0.5]), filt)  # always safe here
        >>> action = policy(np.array([0.0]))
        >>> policy.interventions, policy.arrays()["filter_proposed"].tolist()
        (0, [[-0.5]])
    """

    policy: Callable[[np.ndarray], np.ndarray]
    safety_filter: SafetyFilter
    results: list[FilterResult] = field(default_factory=list)

    def __call__(self, state: np.ndarray) -> np.ndarray:
        """The filtered action of ``policy(state)`` (logged in :attr:`results`)."""
        result = self.safety_filter.filter(state, self.policy(state))
        self.results.append(result)
        return result.action

    @property
    def interventions(self) -> int:
        """Number of steps at which the filter changed the proposal."""
        return sum(r.intervened for r in self.results)

    def arrays(self, steps: int | None = None) -> dict[str, np.ndarray]:
        """``filter_intervened (T,)``, ``filter_status (T,)`` (index into :data:`STATUSES`),
        ``filter_slack (T,)``, ``filter_margin (T,)``, ``filter_proposed (T, F)``,
        ``filter_seconds (T,)`` for the first ``steps`` calls (default: all)."""
        res = self.results[: len(self.results) if steps is None else steps]
        F = self.safety_filter.action_dim
        return {
            "filter_intervened": np.array([r.intervened for r in res], dtype=bool),
            "filter_status": np.array([STATUSES.index(r.status) for r in res], dtype=np.int64),
            "filter_slack": np.array([r.slack for r in res], dtype=np.float64),
            "filter_margin": np.array([r.margin for r in res], dtype=np.float64),
            "filter_proposed": np.array([r.proposed for r in res], dtype=np.float64).reshape(-1, F),
            "filter_seconds": np.array([r.seconds for r in res], dtype=np.float64),
        }


def filter_from_config(
    config: ExperimentConfig,
    model: MGPR,
    constraints: Sequence[Constraint],
    action_bounds: tuple[Sequence[float], Sequence[float]],
    normalizer: StateNormalizer | None = None,
    features: StateFeatures | None = None,
) -> SafetyFilter:
    """The :class:`SafetyFilter` of an experiment's ``[filter]`` table (constraints: ``[safety]``).

    ``config.filter`` (an :class:`~safe_pilco.experiment.schema.ExperimentConfig`'s
    :class:`~safe_pilco.experiment.schema.FilterConfig`) gives ``confidence``, ``horizon`` and
    ``slack_penalty``; the other arguments are those of :class:`SafetyFilter`.

    Example:
        >>> from safe_pilco.experiment.schema import ExperimentConfig, FilterConfig
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.safety import HalfspaceConstraint
        >>> xu = torch.rand(20, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> config = ExperimentConfig(env="x", filter=FilterConfig(confidence=0.9, horizon=3))
        >>> filt = filter_from_config(config, MGPR(xu, xu[:, 1:]), [HalfspaceConstraint([1.0], 0.5)], ([-1.0], [1.0]))
        >>> filt.horizon, filt.confidence, filt.num_rows  # one half-space per step
        (3, 0.9, 3)
    """
    spec = config.filter
    return SafetyFilter(
        model,
        constraints,
        spec.confidence,
        action_bounds,
        normalizer=normalizer,
        features=features,
        horizon=spec.horizon,
        slack_penalty=spec.slack_penalty,
    )
