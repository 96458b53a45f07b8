r"""Chance-constrained GP-MPC: a receding-horizon baseline on the learned GP dynamics.

At every real step, from the measured state ``x_0``, the controller plans ``H`` actions by
sequential quadratic programming (a few iterations, each one QP solved by OSQP):

* **Dynamics**: the GP mean ``μ(x, u)`` (raw units, next decision time, see
  :class:`~safe_pilco.models.GPStepModel`) is linearised along the current plan
  ``(x̄_k, ū_k)``: ``x_{k+1} = μ(x̄_k, ū_k) + A_k (x_k - x̄_k) + B_k (u_k - ū_k)`` with the autograd
  Jacobians ``A_k = ∂μ/∂x``, ``B_k = ∂μ/∂u`` (multiple shooting: the plan's states are decision
  variables and the model is linearised at the previous iterate's states and actions).
* **Uncertainty**: the state covariance is propagated by the same linearisation (open loop,
  no feedback), ``Σ_1 = diag(v_0)``, ``Σ_{k+1} = A_k Σ_k A_kᵀ + diag(v_k)`` with ``v_k`` the GP's
  predictive variance (plus noise) at ``(x̄_k, ū_k)``; it is fixed within one QP.
* **Constraints**: every constraint is linearised at ``x̄_k`` into half-spaces ``aᵀ x <= b``
  (:func:`~safe_pilco.safety.halfspaces.linearize_constraint`; obstacles by their supporting
  half-space) and tightened by the predicted standard deviation, ``aᵀ x_k <= b - z_{1-δ} sqrt(aᵀ Σ_k a) + s``,
  ``k = 1..H``, with slacks ``s >= 0`` penalised by ``ρ Σ s + ε‖s‖²`` (soft constraints: the QP
  is always feasible; a positive slack is reported). Each QP is solved first with the slacks
  fixed at zero (hard constraints) and, only if that fails, again with free slacks. Actions
  are bounded, ``lo <= u_k <= hi``.
* **Cost**: quadratic tracking, ``Σ_{k=1}^{H} (x_k - r)ᵀ Q_k (x_k - r) + Σ_{k=0}^{H-1} u_kᵀ R u_k``
  with ``Q_H = terminal_weight · Q``.

The first planned action is applied; the plan is shifted by one step and warm-starts the next
call. The QP is one OSQP problem with a fixed sparsity pattern updated in place
(:class:`~safe_pilco.safety.qp.InPlaceQP`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..models import MGPR, GPStepModel
from ..policy.features import StateFeatures
from ..transforms import StateNormalizer
from .constraints import Constraint
from .halfspaces import linearize_constraint, num_halfspaces
from .qp import OSQP_SETTINGS, InPlaceQP

if TYPE_CHECKING:
    from ..experiment.schema import ExperimentConfig

__all__ = ["GPMPC", "MPCResult", "mpc_from_config"]


@dataclass
class MPCResult:
    """One receding-horizon step.

    Attributes:
        action: ``(F,)`` the action to apply.
        states: ``(H+1, D)`` planned mean states (``states[0]`` is the measured state).
        actions: ``(H, F)`` planned actions.
        stds: ``(H, D)`` predicted standard deviations of ``x_1..x_H`` (linearised).
        slack: largest constraint slack of the last QP (0: every tightened constraint holds).
        status: ``"solved"``, or ``"fallback"`` (no QP solved: the shifted previous plan's
            first action, or the projected zero action).
        iterations: sequential-linearisation iterations run.
        seconds: wall time of the call.

    Example:
        >>> H, D, F = 3, 2, 1
        >>> r = MPCResult(np.zeros(F), np.zeros((H + 1, D)), np.zeros((H, F)), np.zeros((H, D)), 0.0, "solved", 2, 0.01)
        >>> r.status, r.states.shape, r.actions.shape
        ('solved', (4, 2), (3, 1))
    """

    action: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    stds: np.ndarray
    slack: float
    status: str
    iterations: int
    seconds: float


class GPMPC:
    """Chance-constrained GP-MPC (module docstring).

    Args:
        model: the :class:`~safe_pilco.models.MGPR` dynamics model, or a step model with
            ``predict(x, u)`` and ``linearize(X, U)`` like :class:`~safe_pilco.models.GPStepModel`.
        constraints: state constraints in raw units (``g <= 0`` safe).
        target: ``(D,)`` the reference state ``r``.
        state_weights: ``Q``, ``(D,)`` (diagonal) or ``(D, D)`` positive semi-definite.
        action_weights: ``R``, ``(F,)`` or ``(F, F)`` positive definite.
        action_bounds: ``(low, high)``, each ``(F,)``.
        horizon: ``H`` decisions.
        confidence: ``1 - δ`` of every tightened constraint (per constraint and step).
        iterations: sequential-linearisation iterations per step (stops early when the planned
            actions change by less than ``tol``).
        terminal_weight: ``Q_H = terminal_weight · Q``.
        slack_penalty: ``ρ``. Each QP is first solved with the slacks fixed at zero (hard
            constraints); only if that fails is it solved again with free slacks and the penalty.
        normalizer, features, include_noise: passed to :class:`~safe_pilco.models.GPStepModel` for an ``MGPR``.
        tol: stop the iterations when no planned action moves by more than ``tol``.
        eps: OSQP's absolute and relative tolerances (solutions flagged "solved inaccurate" by
            OSQP are accepted too).

    Example:
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.safety import GPMPC, HalfspaceConstraint
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(40, 2, generator=gen, dtype=torch.float64) - 1  # [x, u]
        >>> noise = 0.01 * torch.randn(40, 1, generator=gen, dtype=torch.float64)
        >>> model = MGPR(xu, 0.5 * xu[:, 1:] + noise)  # x' = x + 0.5 u
        >>> _ = model.fit(restarts=1, maxiter=30, seed=0)
        >>> # drive x to the target 1 while keeping x <= 0.2 with confidence 0.95
        >>> mpc = GPMPC(model, [HalfspaceConstraint([1.0], 0.2)], [1.0], [1.0], [0.01], ([-1.0], [1.0]), horizon=5)
        >>> plan = mpc.plan(np.array([0.0]))
        >>> plan.status, plan.states.shape, bool((plan.states[1:, 0] <= 0.2).all())
        ('solved', (6, 1), True)
        >>> round(float(plan.action[0]), 2)
        0.37
    """

    def __init__(
        self,
        model: MGPR | GPStepModel,
        constraints: Sequence[Constraint],
        target: Sequence[float],
        state_weights: Sequence[float] | np.ndarray,
        action_weights: Sequence[float] | np.ndarray,
        action_bounds: tuple[Sequence[float], Sequence[float]],
        *,
        horizon: int = 10,
        confidence: float = 0.95,
        iterations: int = 3,
        terminal_weight: float = 1.0,
        slack_penalty: float = 1e4,
        normalizer: StateNormalizer | None = None,
        features: StateFeatures | None = None,
        include_noise: bool = True,
        tol: float = 1e-3,
        eps: float = 1e-4,
    ) -> None:
        if isinstance(model, MGPR):
            model = GPStepModel(model, normalizer, features, include_noise=include_noise)
        self.step_model = model
        D, F = model.state_dim, model.action_dim
        self.state_dim, self.action_dim = D, F
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
        if not (isinstance(iterations, int) and iterations >= 1):
            raise ValueError(f"iterations: expected an integer >= 1, got {iterations!r}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence: expected 1 - δ in (0, 1), got {confidence!r}")
        self.horizon, self.iterations = horizon, iterations
        self.z = NormalDist().inv_cdf(float(confidence))
        self.target = _vector(target, D, "target")
        self.Q = _matrix(state_weights, D, "state_weights", definite=False)
        self.R = _matrix(action_weights, F, "action_weights", definite=True)
        low = _vector(action_bounds[0], F, "action_bounds low")
        high = _vector(action_bounds[1], F, "action_bounds high")
        if not (low <= high).all():
            raise ValueError(f"action_bounds: expected low <= high, got {low} and {high}")
        self.low, self.high = low, high
        if not terminal_weight >= 0:
            raise ValueError(f"terminal_weight: expected >= 0, got {terminal_weight!r}")
        if not (slack_penalty > 0 and math.isfinite(slack_penalty)):
            raise ValueError(f"slack_penalty: expected a finite value > 0, got {slack_penalty!r}")
        self.terminal_weight = float(terminal_weight)
        self.slack_penalty = float(slack_penalty)
        self.tol = float(tol)
        self.eps = float(eps)
        self.constraints = list(constraints)
        for i, c in enumerate(self.constraints):
            try:
                num_halfspaces(c)
            except TypeError as exc:
                raise TypeError(f"constraints[{i}]: {exc}") from exc
        self.rows_per_step = sum(num_halfspaces(c) for c in self.constraints)
        self._build()
        self.reset()

    # ----------------------------------------------------------------------------- layout
    def _build(self) -> None:
        H, D, F, m = self.horizon, self.state_dim, self.action_dim, self.rows_per_step
        self._ix = lambda k: slice((k - 1) * D, k * D)  # x_k, k = 1..H
        self._iu = lambda k: slice(H * D + k * F, H * D + (k + 1) * F)  # u_k, k = 0..H-1
        self._is = lambda k: slice(H * (D + F) + (k - 1) * m, H * (D + F) + k * m)  # s at x_k
        n = H * (D + F + m)
        P = np.zeros((n, n))
        for k in range(1, H + 1):
            w = self.terminal_weight if k == H else 1.0
            P[self._ix(k), self._ix(k)] = 2.0 * w * self.Q
            P[self._iu(k - 1), self._iu(k - 1)] = 2.0 * self.R
            P[self._is(k), self._is(k)] = 2e-6 * np.eye(m)
        self._P = P
        rows = H * D + H * m + H * F + H * m
        mask = np.zeros((rows, n), dtype=bool)
        r = 0
        for k in range(H):  # dynamics: x_{k+1} - A_k x_k - B_k u_k = c_k
            mask[r : r + D, self._ix(k + 1)] = np.eye(D, dtype=bool)
            if k > 0:
                mask[r : r + D, self._ix(k)] = True
            mask[r : r + D, self._iu(k)] = True
            r += D
        self._con0 = r
        for k in range(1, H + 1):  # chance constraints: a x_k - s <= b - z σ
            mask[r : r + m, self._ix(k)] = True
            mask[r : r + m, self._is(k)] = np.eye(m, dtype=bool)
            r += m
        self._bnd0 = r
        for k in range(H):  # action bounds
            mask[r : r + F, self._iu(k)] = np.eye(F, dtype=bool)
            r += F
        self._slk0 = r
        for k in range(1, H + 1):  # slacks >= 0
            mask[r : r + m, self._is(k)] = np.eye(m, dtype=bool)
            r += m
        self._n, self._rows = n, rows
        settings = {**OSQP_SETTINGS, "eps_abs": self.eps, "eps_rel": self.eps, "max_iter": 4000}
        self._qp = InPlaceQP(P, mask, accept_inaccurate=True, **settings)
        q = np.zeros(n)
        for k in range(1, H + 1):
            w = self.terminal_weight if k == H else 1.0
            q[self._ix(k)] = -2.0 * w * self.Q @ self.target
            q[self._is(k)] = self.slack_penalty
        self._q = q
        self._q_hard = q.copy()
        self._q_hard[H * (D + F) :] = 0.0

    def reset(self) -> None:
        """Forget the previous plan (call at the start of an episode)."""
        self._plan_u: np.ndarray | None = None
        self._plan_x: np.ndarray | None = None

    # ------------------------------------------------------------------------------ the QP
    def _initial_plan(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H, F = self.horizon, self.action_dim
        if self._plan_u is None or self._plan_x is None:
            U = np.clip(np.zeros((H, F)), self.low, self.high)
            xs = [torch.as_tensor(x0)]
            for k in range(H):
                xs.append(self.step_model.predict(xs[-1], torch.as_tensor(U[k]))[0])
            return torch.stack(xs).numpy(), U
        U = np.concatenate([self._plan_u[1:], self._plan_u[-1:]])
        X = np.concatenate([self._plan_x[1:], self._plan_x[-1:]])
        X[0] = x0
        return X, U

    def _assemble(
        self, x0: np.ndarray, X: np.ndarray, U: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """QP matrix, bounds and predicted stds linearised along ``X: (H+1, D)``, ``U: (H, F)``."""
        H, D, F, m = self.horizon, self.state_dim, self.action_dim, self.rows_per_step
        X = X.copy()
        X[0] = x0
        mean, var, jx, ju = self.step_model.linearize(torch.as_tensor(X[:H]), torch.as_tensor(U))
        mean, var, jx, ju = mean.numpy(), var.numpy(), jx.numpy(), ju.numpy()
        A = np.zeros((self._rows, self._n))
        lo = np.full(self._rows, -np.inf)
        hi = np.full(self._rows, np.inf)
        stds = np.zeros((H, D))
        S = np.zeros((D, D))
        for k in range(H):
            r = k * D
            c = mean[k] - jx[k] @ X[k] - ju[k] @ U[k]
            A[r : r + D, self._ix(k + 1)] = np.eye(D)
            if k > 0:
                A[r : r + D, self._ix(k)] = -jx[k]
            else:
                c = c + jx[k] @ x0
            A[r : r + D, self._iu(k)] = -ju[k]
            lo[r : r + D] = hi[r : r + D] = c
            S = jx[k] @ S @ jx[k].T + np.diag(var[k])
            stds[k] = np.sqrt(np.maximum(np.diag(S), 0.0))
            r = self._con0 + k * m
            # linearise the constraints at the plan's state x̄_{k+1}
            point = X[k + 1] if k + 1 < len(X) else mean[k]
            rows = [linearize_constraint(con, point, fallback=x0) for con in self.constraints]
            if rows:
                a = np.vstack([ab[0] for ab in rows])
                b = np.concatenate([ab[1] for ab in rows])
                sigma = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", a, S, a), 0.0))
                norms = np.linalg.norm(a, axis=1)
                scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 1.0)
                A[r : r + m, self._ix(k + 1)] = a * scale[:, None]
                A[r : r + m, self._is(k + 1)] = -np.eye(m)
                with np.errstate(invalid="ignore"):
                    hi[r : r + m] = np.where(np.isfinite(b), (b - self.z * sigma) * scale, np.inf)
            r = self._bnd0 + k * F
            A[r : r + F, self._iu(k)] = np.eye(F)
            lo[r : r + F], hi[r : r + F] = self.low, self.high
            r = self._slk0 + k * m
            A[r : r + m, self._is(k + 1)] = np.eye(m)
            lo[r : r + m] = 0.0
        return A, lo, hi, stds

    def plan(self, state: np.ndarray) -> MPCResult:
        """Plan from the measured raw ``state: (D,)`` and return the first action."""
        t0 = time.perf_counter()
        x0 = np.asarray(state, dtype=np.float64).reshape(-1)
        if x0.shape != (self.state_dim,):
            raise ValueError(f"state: expected shape ({self.state_dim},), got {x0.shape}")
        H, D, F = self.horizon, self.state_dim, self.action_dim
        X, U = self._initial_plan(x0)
        stds = np.full((H, D), np.nan)
        slack, status, it = math.nan, "fallback", 0
        try:
            for it in range(1, self.iterations + 1):  # noqa: B007 (reported below)
                A, lo, hi, stds = self._assemble(x0, X, U)
                hard_hi = hi.copy()
                hard_hi[self._slk0 :] = 0.0  # slacks fixed at zero: hard constraints
                v, _ = self._qp.solve(self._q_hard, A, lo, hard_hi)
                if v is None:
                    v, _ = self._qp.solve(self._q, A, lo, hi)
                if v is None:
                    break
                U_new = np.clip(v[H * D : H * (D + F)].reshape(H, F), self.low, self.high)
                X = np.vstack([x0[None], v[: H * D].reshape(H, D)])
                slack = float(np.maximum(v[H * (D + F) :], 0.0).max(initial=0.0))
                status = "solved"
                change = float(np.abs(U_new - U).max())
                U = U_new
                if change < self.tol:
                    break
        except Exception:  # never raise in the control loop: fall back to the shifted plan
            status = "fallback"
        if status != "solved":
            X, U = self._initial_plan(x0)
            self.reset()
        else:
            self._plan_x, self._plan_u = X, U
        return MPCResult(
            action=np.clip(U[0], self.low, self.high),
            states=X,
            actions=U,
            stds=stds,
            slack=slack,
            status=status,
            iterations=it,
            seconds=time.perf_counter() - t0,
        )

    def __call__(self, state: np.ndarray) -> np.ndarray:
        """The first planned action at ``state`` (a policy ``state -> action``)."""
        return self.plan(state).action


def _vector(value: object, n: int, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (n,) or not np.isfinite(v).all():
        raise ValueError(f"{name}: expected {n} finite numbers, got shape {v.shape}")
    return v


def _matrix(value: object, n: int, name: str, *, definite: bool) -> np.ndarray:
    M = np.asarray(value, dtype=np.float64)
    if M.shape == (n,):
        M = np.diag(M)
    if M.shape != (n, n) or not np.isfinite(M).all():
        raise ValueError(f"{name}: expected shape ({n},) or ({n}, {n}), got {M.shape}")
    M = 0.5 * (M + M.T)
    smallest = float(np.linalg.eigvalsh(M).min())
    if (definite and smallest <= 0) or smallest < -1e-12:
        kind = "positive definite" if definite else "positive semi-definite"
        raise ValueError(
            f"{name}: expected a symmetric {kind} matrix (smallest eigenvalue {smallest:.3g})"
        )
    return M


def mpc_from_config(
    config: ExperimentConfig,
    model: MGPR,
    constraints: Sequence[Constraint],
    action_bounds: tuple[Sequence[float], Sequence[float]],
    normalizer: StateNormalizer | None = None,
    features: StateFeatures | None = None,
) -> GPMPC:
    """The :class:`GPMPC` of an experiment's ``[mpc]`` table.

    The reference is ``cost.target``; empty ``mpc.state_weights`` take ``cost.weights`` (a
    diagonal or a matrix on the state), empty ``mpc.action_weights`` 0.01 per action.
    Invalid weights raise :class:`~safe_pilco.experiment.config.ConfigError` naming the key.

    Example:
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.safety import HalfspaceConstraint
        >>> xu = torch.rand(20, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> from safe_pilco.experiment.schema import CostConfig, ExperimentConfig, MPCConfig
        >>> config = ExperimentConfig(
        ...     env="x", mpc=MPCConfig(horizon=5), cost=CostConfig(target=[1.0], weights=[2.0])
        ... )
        >>> mpc = mpc_from_config(config, MGPR(xu, xu[:, 1:]), [HalfspaceConstraint([1.0], 0.2)], ([-1.0], [1.0]))
        >>> mpc.horizon, mpc.Q.tolist(), mpc.R.tolist()  # Q from cost.weights, R 0.01 per action
        (5, [[2.0]], [[0.01]])
    """
    from ..experiment.config import ConfigError

    spec, cost = config.mpc, config.cost
    F = len(np.asarray(action_bounds[0]).reshape(-1))
    state_weights = spec.state_weights or cost.weights
    try:
        return GPMPC(
            model,
            constraints,
            cost.target,
            state_weights,
            spec.action_weights or [0.01] * F,
            action_bounds,
            horizon=spec.horizon,
            confidence=spec.confidence,
            iterations=spec.iterations,
            terminal_weight=spec.terminal_weight,
            slack_penalty=spec.slack_penalty,
            normalizer=normalizer,
            features=features,
        )
    except ValueError as exc:
        key = "mpc.state_weights" if "state_weights" in str(exc) else "mpc"
        raise ConfigError(f"{key}: {exc}") from exc
