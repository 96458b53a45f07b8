"""The run-time safety filter: QP against scipy, fast path, boundary, fallbacks, the environment."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from safe_pilco.experiment.rollout import random_policy, rollout
from safe_pilco.models import MGPR
from safe_pilco.safety.constraints import HalfspaceConstraint
from safe_pilco.safety.filter import STATUSES, FilteredPolicy, SafetyFilter


@pytest.fixture(scope="module")
def gp(double_integrator_gp: MGPR) -> MGPR:
    """The double-integrator GP of ``tests/conftest.py`` (state px, py, vx, vy; action ax, ay)."""
    return double_integrator_gp


def bounds(F: int = 2) -> tuple[np.ndarray, np.ndarray]:
    return -np.ones(F), np.ones(F)


# ------------------------------------------------------------------------ the QP itself
@pytest.mark.parametrize("seed", range(6))
def test_qp_matches_scipy_slsqp_on_random_instances(gp: MGPR, seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 6))
    constraints = [HalfspaceConstraint(rng.standard_normal(4), 0.0) for _ in range(m)]
    L = rng.standard_normal((2, 2))
    W = L @ L.T + 0.3 * np.eye(2)
    filt = SafetyFilter(gp, constraints, 0.9, bounds(), weights=W)
    G = rng.standard_normal((m, 2))
    feasible = rng.uniform(-0.8, 0.8, size=2)
    h = G @ feasible + rng.uniform(0.0, 0.5, size=m)
    proposed = rng.uniform(-3, 3, size=2)
    u, slack, status = filt.solve_qp(proposed, G, h)
    assert status == "solved" and u is not None and slack is not None
    assert np.all(slack == 0)

    res = minimize(
        lambda v: (v - proposed) @ W @ (v - proposed),
        feasible,
        jac=lambda v: 2 * W @ (v - proposed),
        bounds=[(-1, 1), (-1, 1)],
        constraints=[{"type": "ineq", "fun": lambda v: h - G @ v, "jac": lambda v: -G}],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert res.success
    np.testing.assert_allclose(u, res.x, atol=1e-5)
    assert np.all(G @ u <= h + 1e-6) and np.all(np.abs(u) <= 1 + 1e-12)


def test_soft_qp_is_used_when_the_constraints_conflict(gp: MGPR) -> None:
    # u_0 <= -2 contradicts the bound u_0 >= -1: the hard QP is infeasible.
    filt = SafetyFilter(gp, [HalfspaceConstraint([1, 0, 0, 0], 0.0)], 0.9, bounds())
    G, h = np.array([[1.0, 0.0]]), np.array([-2.0])
    u, slack, status = filt.solve_qp(np.array([0.5, 0.3]), G, h)
    assert status == "soft" and u is not None and slack is not None
    # the L1 penalty makes u_0 as small as the bounds allow; u_1 is left as proposed
    np.testing.assert_allclose(u, [-1.0, 0.3], atol=1e-5)
    np.testing.assert_allclose(slack, [1.0], atol=1e-5)
    # the interior-point fallback of the soft QP solves the same problem (Clarabel's default
    # gap tolerance 1e-8 is relative to an objective of size ρ = 1e4: ~1e-4 absolute)
    u_ip, s_ip, ip_status = filt._soft_interior_point(np.array([0.5, 0.3]), G, h)
    assert ip_status == "optimal" and u_ip is not None and s_ip is not None
    np.testing.assert_allclose(u_ip, u, atol=1e-4)
    np.testing.assert_allclose(s_ip, slack, atol=1e-4)
    assert filt._cvx is not None and filt._cvx[0].is_dpp()


# --------------------------------------------------------------- filter on a real GP
def test_safe_proposal_is_returned_unchanged(gp: MGPR) -> None:
    wall = HalfspaceConstraint([1.0, 0.0, 0.0, 0.0], 2.0)  # px <= 2
    filt = SafetyFilter(gp, [wall], 0.95, bounds())
    proposed = np.array([0.7, -0.2])
    result = filt.filter(np.array([0.0, 0.0, 0.5, 0.0]), proposed)
    assert result.status == "unchanged" and not result.intervened
    assert np.array_equal(result.action, proposed) and result.slack == 0.0
    assert result.margin < 0


def _fd_prediction(gp: MGPR, state: np.ndarray, u: np.ndarray, eps: float = 1e-4):
    """Mean, var and ∂mean/∂u of the next state straight from MGPR.predict (central differences)."""

    def mean_var(action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inp = torch.as_tensor(np.concatenate([state, action]))
        m, v = gp.predict(inp)
        return state + m.numpy(), v.numpy() + gp.noise_variance.detach().numpy()

    J = np.stack(
        [(mean_var(u + eps * e)[0] - mean_var(u - eps * e)[0]) / (2 * eps) for e in np.eye(len(u))],
        axis=1,
    )
    return (*mean_var(u), J)


def test_unsafe_proposal_is_moved_to_the_boundary(gp: MGPR) -> None:
    state = np.array([1.5, 0.0, 1.0, 0.2])  # heading for the wall px <= 1.7
    wall = HalfspaceConstraint([1.0, 0.0, 0.0, 0.0], 1.7)
    filt = SafetyFilter(gp, [wall], 0.95, bounds())
    proposed = np.array([1.0, 0.5])
    result = filt.filter(state, proposed)
    assert result.status == "solved" and result.intervened
    # independent linearisation of the chance constraint from MGPR.predict
    mu, var, J = _fd_prediction(gp, state, proposed)
    a = np.array([1.0, 0.0, 0.0, 0.0])
    z = NormalDist().inv_cdf(0.95)
    c = J.T @ a
    g_prop = a @ mu + z * math.sqrt(a**2 @ var) - 1.7
    assert g_prop > 0  # the proposal is unsafe
    g_new = g_prop + c @ (result.action - proposed)
    assert abs(g_new) < 1e-6  # the constraint is active at the returned action
    # with W = I and one active constraint inside the bounds the answer is the projection
    expected = proposed - g_prop / (c @ c) * c
    assert np.all(np.abs(expected) <= 1)
    np.testing.assert_allclose(result.action, expected, atol=1e-6)
    assert abs(result.margin) < 1e-6


def test_infeasible_step_falls_back_to_soft_then_backup(gp: MGPR) -> None:
    state = np.array([0.0, 0.0, 0.0, 0.0])
    # px' <= -1 and px' >= 1 at once: infeasible for every action
    pinch = [HalfspaceConstraint([1, 0, 0, 0], -1.0), HalfspaceConstraint([-1, 0, 0, 0], -1.0)]
    filt = SafetyFilter(gp, pinch, 0.95, bounds(), backup=np.array([0.0, -0.5]))
    result = filt.filter(state, np.array([0.5, 0.5]))
    assert result.status == "soft" and result.intervened and result.slack > 0.9
    assert np.all(np.abs(result.action) <= 1)
    # a non-finite state cannot be filtered: the user's backup action, never an exception
    bad = filt.filter(np.array([np.nan, 0.0, 0.0, 0.0]), np.array([0.5, 0.5]))
    assert bad.status == "backup" and np.array_equal(bad.action, [0.0, -0.5])
    assert "non-finite" in bad.message
    # without a backup: the proposal projected onto the action bounds
    plain = SafetyFilter(gp, pinch, 0.95, bounds())
    out = plain.filter(np.array([np.inf, 0, 0, 0]), np.array([3.0, -0.2]))
    assert out.status == "backup" and np.array_equal(out.action, [1.0, -0.2])


def test_out_of_bounds_proposal_is_projected(gp: MGPR) -> None:
    filt = SafetyFilter(gp, [HalfspaceConstraint([1, 0, 0, 0], 100.0)], 0.95, bounds())
    result = filt.filter(np.zeros(4), np.array([2.5, -0.3]))
    assert result.status == "solved" and result.intervened
    np.testing.assert_allclose(result.action, [1.0, -0.3], atol=1e-7)


def test_bad_arguments_name_themselves(gp: MGPR) -> None:
    wall = HalfspaceConstraint([1.0, 0.0, 0.0, 0.0], 2.0)
    with pytest.raises(ValueError, match="confidence"):
        SafetyFilter(gp, [wall], 1.5, bounds())
    with pytest.raises(ValueError, match=r"action_bounds.*\(2,\)"):
        SafetyFilter(gp, [wall], 0.9, (np.zeros(3), np.ones(3)))
    with pytest.raises(ValueError, match="weights"):
        SafetyFilter(gp, [wall], 0.9, bounds(), weights=[1.0, -1.0])
    with pytest.raises(ValueError, match="constraints\\[0\\]"):
        SafetyFilter(gp, [HalfspaceConstraint([1.0, 0.0], 2.0)], 0.9, bounds())
    filt = SafetyFilter(gp, [wall], 0.9, bounds())
    with pytest.raises(ValueError, match=r"state: expected shape \(4,\)"):
        filt.filter(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="proposed_action"):
        filt.filter(np.zeros(4), np.zeros(3))


# ---------------------------------------------------------------------- the environment
def test_random_policy_in_obstacle_navigation_violates_less_when_filtered(
    obstacle_navigation_gp,
) -> None:
    env, model, obstacle = obstacle_navigation_gp
    box = (env.action_space.low, env.action_space.high)
    filters = {H: SafetyFilter(model, [obstacle], 0.95, box, horizon=H) for H in (1, 5)}
    violations = {"none": 0, 1: 0, 5: 0}
    interventions = {1: 0, 5: 0}
    for seed in range(10, 20):
        rng = np.random.default_rng(seed)
        violations["none"] += int(
            rollout(env, random_policy(env.action_space, rng), 40, seed=seed).violations.sum()
        )
        for H, filt in filters.items():
            policy = FilteredPolicy(
                random_policy(env.action_space, np.random.default_rng(seed)), filt
            )
            ep = rollout(env, policy, 40, seed=seed)
            violations[H] += int(ep.violations.sum())
            interventions[H] += policy.interventions
            arrays = policy.arrays()
            assert arrays["filter_intervened"].shape == (ep.length,)
            assert set(arrays["filter_status"].tolist()) <= set(range(len(STATUSES)))
            np.testing.assert_allclose(
                ep.actions[~arrays["filter_intervened"]],
                arrays["filter_proposed"][~arrays["filter_intervened"]],
            )
    env.close()
    print(f"violations over 10 seeds x 40 steps: {violations}, interventions {interventions}")
    assert violations["none"] > 0
    assert violations[5] < violations["none"]
    assert violations[1] <= violations["none"]
