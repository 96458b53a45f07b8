"""The in-episode monitor: the Mahalanobis tube against an independent computation and Monte
Carlo, and its hand-over on a scripted system whose real dynamics drift away from the model."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.stats import chi2

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
from safe_pilco.experiment.rollout import controller_policy, rollout
from safe_pilco.policy.features import StateFeatures
from safe_pilco.safety.constraints import BoxConstraint, EllipsoidObstacle, HalfspaceConstraint
from safe_pilco.safety.monitor import LinearBackup, MonitoredPolicy, TubeMonitor, constrained_dims
from safe_pilco.transforms import StateNormalizer

F64 = torch.float64
K_SE = 5.0  # standard errors allowed (seeded draws: a pass or a failure is deterministic)


def _explicit_distance(x: np.ndarray, m: np.ndarray, S: np.ndarray, dims: list[int]) -> float:
    """``(x_I - m_I)ᵀ S_II⁻¹ (x_I - m_I)`` written out with an explicit inverse."""
    d = x[dims] - m[dims]
    return float(d @ np.linalg.inv(S[np.ix_(dims, dims)]) @ d)


def test_distance_and_threshold_against_an_explicit_inverse_and_scipy() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 3, 3))
    covs = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)
    means = rng.normal(size=(4, 3))
    for dims, confidence in (([0, 2], 0.99), ([1], 0.9), ([0, 1, 2], 0.999)):
        monitor = TubeMonitor(means, covs, dims, confidence)
        assert monitor.threshold == pytest.approx(chi2.ppf(confidence, len(dims)), rel=1e-12)
        states = rng.normal(size=(4, 3))
        want = [_explicit_distance(states[t], means[t], covs[t], dims) for t in range(4)]
        np.testing.assert_allclose(monitor.distances(states), want, rtol=1e-10)


def test_states_drawn_from_the_prediction_leave_the_tube_at_rate_one_minus_c() -> None:
    """Under a correct prediction ``d² ~ χ²_k``: the fraction of states outside the tube is
    ``1 - c`` within standard errors (a correlated 2-D marginal of a 3-D state)."""
    rng = np.random.default_rng(1)
    mean = np.array([0.5, -1.0, 2.0])
    cov = np.array([[0.5, 0.3, 0.1], [0.3, 0.4, -0.1], [0.1, -0.1, 0.3]])
    monitor = TubeMonitor(mean[None].repeat(2, 0), cov[None].repeat(2, 0), [0, 1], 0.9)
    N = 20000
    x = rng.multivariate_normal(mean, cov, size=N)
    outside = np.array([monitor.distance(1, s) > monitor.threshold for s in x])
    assert abs(outside.mean() - 0.1) <= K_SE * math.sqrt(0.1 * 0.9 / N)


def test_constrained_dims_are_the_coordinates_the_constraints_read() -> None:
    constraints = [
        BoxConstraint([-1.0], [1.0], [3]),
        EllipsoidObstacle.circle([0.0, 0.0], 1.0, [0, 2]),
        HalfspaceConstraint([0.0, 2.0, 0.0, 0.0], 1.0),
    ]
    assert constrained_dims(constraints) == (0, 1, 2, 3)
    assert constrained_dims(constraints[:1]) == (3,)


def test_bad_arguments_are_named() -> None:
    means, covs = np.zeros((3, 2)), np.broadcast_to(np.eye(2), (3, 2, 2))
    for kwargs, name in [
        ({"dims": [2]}, "dims"),
        ({"dims": []}, "dims"),
        ({"dims": [0, 0]}, "dims"),
        ({"dims": [0], "confidence": 1.0}, "confidence"),
    ]:
        with pytest.raises(ValueError, match=f"^{name}: "):
            TubeMonitor(means, covs, **{"confidence": 0.9, **kwargs})
    with pytest.raises(ValueError, match=r"^means "):
        TubeMonitor(means, covs[:, :1], [0], 0.9)
    monitor = TubeMonitor(means, covs, [0], 0.9)
    with pytest.raises(ValueError, match=r"^action: "):
        MonitoredPolicy(lambda x: x, monitor, "brake")
    with pytest.raises(ValueError, match=r"^backup: "):
        MonitoredPolicy(lambda x: x, monitor, "zero")


# ------------------------------------------------------------ a system that leaves its model
DRIFT_FROM = 3  # the real system drifts from this step on; the GP never saw it


class DriftingCart(gym.Env):
    """``p' = p + 0.2 v``, ``v' = 0.9 v + 0.3 u`` (the model's data) plus, from step
    ``DRIFT_FROM`` on, a push ``+0.003`` on ``p`` per step (when ``drift``). Counts its steps."""

    def __init__(self, drift: bool) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.drift, self.steps = drift, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x = 0, np.array([0.6, 0.0])
        return self.x.copy(), {}

    def step(self, action):
        u = float(np.clip(action, -1.0, 1.0)[0])
        p, v = self.x
        self.x = np.array([p + 0.2 * v, 0.9 * v + 0.3 * u])
        if self.drift and self.t >= DRIFT_FROM:
            self.x[0] += 0.003
        self.t += 1
        self.steps += 1
        return self.x.copy(), 0.0, False, False, {}


def _cart_problem(horizon: int = 12) -> PILCO:
    """The GP of the cart's drift-free dynamics (fixed hyperparameters, 80 points) and a
    stabilising linear controller, started at a near-deterministic state."""
    g = torch.Generator().manual_seed(0)
    xu = torch.cat(
        [
            2 * torch.rand(80, 2, generator=g, dtype=F64) - 1,
            2 * torch.rand(80, 1, generator=g, dtype=F64) - 1,
        ],
        -1,
    )
    _, v, u = xu.unbind(-1)
    delta = torch.stack([0.2 * v, -0.1 * v + 0.3 * u], -1)
    gp = MGPR(
        xu,
        delta,
        lengthscales=torch.tensor([[3.0, 3.0, 3.0], [3.0, 3.0, 3.0]], dtype=F64),
        signal_variance=torch.tensor([0.05, 0.05], dtype=F64),
        noise_variance=torch.tensor([1e-5, 1e-5], dtype=F64),
    )
    controller = LinearController(2, 1, 1.0, "sin", generator=g)
    with torch.no_grad():
        controller.weight.copy_(torch.tensor([[-1.0, -1.5]], dtype=F64))
        controller.bias.zero_()
    cost = SaturatingCost(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    m0 = torch.tensor([0.6, 0.0], dtype=F64)
    s0 = 1e-6 * torch.eye(2, dtype=F64)
    return PILCO(gp, controller, cost, horizon, m0, s0)


def _run(pilco: PILCO, action: str, drift: bool, backup=None, confidence: float = 0.99):
    with torch.no_grad():
        means, covs = pilco.propagate()
    monitor = TubeMonitor(means.numpy(), covs.numpy(), [0, 1], confidence)
    policy = controller_policy(pilco.controller, StateNormalizer.identity(2), StateFeatures(2))
    monitored = MonitoredPolicy(policy, monitor, action, backup)
    env = DriftingCart(drift)
    episode = rollout(env, monitored, pilco.horizon)
    return episode, monitored, env, policy, means.numpy(), covs.numpy()


def _first_crossing(states: np.ndarray, means: np.ndarray, covs: np.ndarray, q: float) -> int:
    """The first step ``t >= 1`` with ``d²_t > q``, computed independently (explicit inverse)."""
    for t in range(1, states.shape[0]):
        if _explicit_distance(states[t], means[t], covs[t], [0, 1]) > q:
            return t
    raise AssertionError("the state never left the tube")


def test_without_the_drift_the_real_system_stays_inside_the_tube() -> None:
    episode, monitored, *_ = _run(_cart_problem(), "zero", False, lambda x: np.zeros(1))
    assert monitored.events == [] and not monitored.handed_over and episode.length == 12
    assert max(monitored.distances) < monitored.monitor.threshold


def test_zero_hand_over_at_the_step_the_distance_crosses_the_threshold() -> None:
    pilco = _cart_problem()
    episode, monitored, env, policy, means, covs = _run(pilco, "zero", True, lambda x: np.zeros(1))
    q = chi2.ppf(0.99, 2)
    t_star = _first_crossing(episode.states, means, covs, q)
    assert t_star > DRIFT_FROM + 1  # not at once: the first drifted state is still inside
    assert [(e.step, e.action) for e in monitored.events] == [(t_star, "zero")]
    assert monitored.events[0].distance == pytest.approx(
        _explicit_distance(episode.states[t_star], means[t_star], covs[t_star], [0, 1]), rel=1e-9
    )
    assert episode.length == 12 and env.steps == 12
    for t in range(t_star):  # the policy acted before the hand-over ...
        np.testing.assert_allclose(episode.actions[t], policy(episode.states[t]), rtol=1e-12)
    assert not np.any(episode.actions[t_star:])  # ... and the zero action from it on
    assert monitored.backup_steps == [t >= t_star for t in range(12)]
    arrays = monitored.arrays(episode.states)
    np.testing.assert_array_equal(
        arrays["monitor_distance"][: len(monitored.distances)], monitored.distances
    )
    assert arrays["monitor_event_step"].tolist() == [t_star]
    assert arrays["monitor_event_action"].tolist() == ["zero"]
    assert float(arrays["monitor_threshold"]) == pytest.approx(q, rel=1e-12)


def test_stop_ends_the_episode_before_acting_at_the_crossing() -> None:
    pilco = _cart_problem()
    episode, monitored, env, _, means, covs = _run(pilco, "stop", True)
    t_star = _first_crossing(episode.states, means, covs, chi2.ppf(0.99, 2))
    assert t_star == episode.length  # the last recorded state is the one outside
    assert env.steps == t_star  # no step was taken from it
    assert [(e.step, e.action) for e in monitored.events] == [(t_star, "stop")]


def test_controller_hand_over_applies_the_linear_backup() -> None:
    pilco = _cart_problem()
    brake = LinearBackup(
        np.array([[2.0, 3.0]]), np.array([0.0, 0.0]), np.array([-1.0]), np.array([1.0])
    )
    episode, monitored, _, _, means, covs = _run(pilco, "controller", True, brake)
    t_star = _first_crossing(episode.states, means, covs, chi2.ppf(0.99, 2))
    assert monitored.events[0].step == t_star
    for t in range(t_star, episode.length):
        x = episode.states[t]
        want = np.clip(-(2.0 * x[0] + 3.0 * x[1]), -1.0, 1.0)
        assert episode.actions[t, 0] == pytest.approx(want, rel=1e-12)


def test_record_keeps_the_policy_and_records_every_step_outside() -> None:
    pilco = _cart_problem()
    episode, monitored, _, policy, means, covs = _run(pilco, "record", True)
    q = chi2.ppf(0.99, 2)
    outside = [
        t
        for t in range(1, episode.length)
        if _explicit_distance(episode.states[t], means[t], covs[t], [0, 1]) > q
    ]
    assert len(outside) >= 2 and [e.step for e in monitored.events] == outside
    assert not monitored.handed_over and not any(monitored.backup_steps)
    for t in range(episode.length):
        np.testing.assert_allclose(episode.actions[t], policy(episode.states[t]), rtol=1e-12)
