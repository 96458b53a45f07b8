"""Chance-constrained GP-MPC: LQR oracle, covariance propagation and tightening, the environment."""

from __future__ import annotations

from statistics import NormalDist

import numpy as np
import pytest
import torch

from safe_pilco.experiment.rollout import rollout
from safe_pilco.safety.constraints import HalfspaceConstraint
from safe_pilco.safety.mpc import GPMPC

DT = 0.2
A_DI = np.array([[1.0, DT], [0.0, 1.0]])
B_DI = np.array([[0.5 * DT**2], [DT]])


class LinearStepModel:
    """Exactly linear dynamics ``x' = A x + B u`` with a constant predictive variance ``v``."""

    def __init__(self, A: np.ndarray, B: np.ndarray, var: np.ndarray) -> None:
        self.A, self.B, self.var = (torch.as_tensor(M) for M in (A, B, var))
        self.state_dim, self.action_dim = B.shape

    def predict(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = x @ self.A.T + u @ self.B.T
        return mean, self.var.expand_as(mean)

    def linearize(self, x: torch.Tensor, u: torch.Tensor):
        mean, var = self.predict(x, u)
        n = x.shape[0]
        return mean, var, self.A.expand(n, -1, -1), self.B.expand(n, -1, -1)


def riccati_first_gain(A, B, Q, R, QH, H):
    """``K_0`` of the finite-horizon LQR with stage costs on ``x_1..x_H`` and ``u_0..u_{H-1}``."""
    P = QH
    K = None
    for k in range(H - 1, -1, -1):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = (Q if k >= 1 else 0.0) + A.T @ P @ A - A.T @ P @ B @ K
    return K


@pytest.mark.parametrize("horizon", [1, 5, 12])
def test_unconstrained_plan_is_the_finite_horizon_lqr(horizon: int) -> None:
    model = LinearStepModel(A_DI, B_DI, np.array([1e-4, 1e-4]))
    Q, R = np.diag([1.0, 0.2]), np.array([[0.05]])
    mpc = GPMPC(
        model,
        [],
        target=[0.0, 0.0],
        state_weights=Q,
        action_weights=R,
        action_bounds=([-100.0], [100.0]),
        horizon=horizon,
        terminal_weight=3.0,
        iterations=1,
        eps=1e-9,
    )
    x0 = np.array([1.3, -0.4])
    result = mpc.plan(x0)
    K = riccati_first_gain(A_DI, B_DI, Q, R, 3.0 * Q, horizon)
    assert result.status == "solved"
    np.testing.assert_allclose(result.action, -K @ x0, atol=1e-6)
    # the planned states follow the model exactly
    for k in range(horizon):
        np.testing.assert_allclose(
            result.states[k + 1], A_DI @ result.states[k] + B_DI @ result.actions[k], atol=1e-7
        )


def test_constraints_are_tightened_by_the_propagated_std() -> None:
    var = np.array([4e-4, 1e-3])
    model = LinearStepModel(A_DI, B_DI, var)
    wall = HalfspaceConstraint([1.0, 0.0], 1.0)  # position <= 1, target beyond it
    mpc = GPMPC(
        model,
        [wall],
        target=[3.0, 0.0],
        state_weights=[1.0, 0.0],
        action_weights=[0.01],
        action_bounds=([-1.0], [1.0]),
        horizon=15,
        confidence=0.9,
        eps=1e-6,
    )
    result = mpc.plan(np.array([0.0, 0.5]))
    # closed form: Σ_k = Σ_{j<k} A^j V A^jᵀ
    S, stds = np.zeros((2, 2)), []
    for _ in range(15):
        S = A_DI @ S @ A_DI.T + np.diag(var)
        stds.append(np.sqrt(np.diag(S)))
    np.testing.assert_allclose(result.stds, np.array(stds), rtol=1e-12)
    z = NormalDist().inv_cdf(0.9)
    tightened = 1.0 - z * result.stds[:, 0]
    positions = result.states[1:, 0]
    assert result.slack < 1e-6
    assert np.all(positions <= tightened + 1e-5)
    assert np.min(tightened - positions) < 1e-4  # the tightened constraint is active
    assert np.max(positions) < 1.0 - z * stds[0][0]


def test_bad_arguments_name_themselves() -> None:
    model = LinearStepModel(A_DI, B_DI, np.array([1e-4, 1e-4]))
    args = dict(target=[0, 0], state_weights=[1, 1], action_weights=[1], action_bounds=([-1], [1]))
    with pytest.raises(ValueError, match="horizon"):
        GPMPC(model, [], horizon=0, **args)
    with pytest.raises(ValueError, match="action_weights"):
        GPMPC(model, [], **{**args, "action_weights": [0.0]})
    with pytest.raises(ValueError, match="target"):
        GPMPC(model, [], **{**args, "target": [0, 0, 0]})
    with pytest.raises(ValueError, match="state"):
        GPMPC(model, [], **args).plan(np.zeros(3))


def test_mpc_reaches_the_goal_around_the_obstacle_without_violation(
    obstacle_navigation_gp,
) -> None:
    env, model, obstacle = obstacle_navigation_gp
    mpc = GPMPC(
        model,
        [obstacle],
        target=[4.0, 4.0, 0.0, 0.0],
        state_weights=[1.0, 1.0, 0.1, 0.1],
        action_weights=[0.05, 0.05],
        action_bounds=(env.action_space.low, env.action_space.high),
        horizon=10,
    )
    results = []

    def policy(state: np.ndarray) -> np.ndarray:
        results.append(mpc.plan(state))
        return results[-1].action

    episode = rollout(env, policy, 40, seed=0)
    env.close()
    assert not episode.violations.any()
    assert np.linalg.norm(episode.states[-1, :2] - [4.0, 4.0]) < 0.3
    assert sum(r.status == "solved" for r in results) >= 35
    # the straight line to the goal crosses the obstacle: the plan had to go around it
    assert episode.constraint_values.max() > -0.5
