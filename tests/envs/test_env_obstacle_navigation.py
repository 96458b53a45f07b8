"""Tests of envs/obstacle_navigation.py (SafePilco/ObstacleNavigation-v0)."""

from __future__ import annotations

import numpy as np
import pytest
from safe_pilco_envs import ObstacleNavigationEnv
from safe_pilco_envs._common import rk4_zoh


def test_double_integrator_matrices_closed_form() -> None:
    env = ObstacleNavigationEnv()
    dt = env.dt
    eye = np.eye(2)
    np.testing.assert_allclose(env.A, np.block([[eye, dt * eye], [0 * eye, eye]]), atol=1e-15)
    np.testing.assert_allclose(env.B, np.vstack([0.5 * dt * dt * eye, dt * eye]), atol=1e-15)


def test_damped_transition_is_the_exact_zoh_flow() -> None:
    env = ObstacleNavigationEnv(damping=0.4, obs_noise_std=0.0)
    x = np.array([0.5, -1.0, 0.3, 0.8])
    u = np.array([0.7, -0.2])
    fine = rk4_zoh(env.dynamics, x, u, env.dt, 200)
    np.testing.assert_allclose(env.transition(x, u), fine, atol=1e-12)
    env.reset(seed=0, options={"state": x})
    obs, *_ = env.step(u)
    np.testing.assert_allclose(obs, env.A @ x + env.B @ u, atol=1e-12)


@pytest.mark.parametrize(
    ("p", "expected"),
    [
        ((2.0, 2.0), 0.8),  # centre of the obstacle: r - 0
        ((2.3, 2.4), 0.3),  # |p - c| = 0.5
        ((0.0, 0.0), 0.8 - np.sqrt(8.0)),  # the start
        ((5.0, 6.0), 0.8 - 5.0),  # |p - c| = 5 (3-4-5 triangle)
    ],
)
def test_constraint_values_default_obstacle(p: tuple[float, float], expected: float) -> None:
    env = ObstacleNavigationEnv()
    _, info = env.reset(seed=0, options={"state": [p[0], p[1], 0.0, 0.0]})
    assert info["constraint_values"].shape == (1,)
    assert info["constraint_values"][0] == pytest.approx(expected, abs=1e-12)
    assert info["violation"] is bool(expected > 0)


def test_boundary_is_safe() -> None:
    env = ObstacleNavigationEnv(obstacles=[(2.0, 2.0, 0.5)])
    _, info = env.reset(seed=0, options={"state": [2.5, 2.0, 0.0, 0.0]})  # |p - c| = r exactly
    assert info["constraint_values"][0] == 0.0
    assert info["violation"] is False


def test_constraint_values_several_obstacles_and_goal_distance() -> None:
    env = ObstacleNavigationEnv(obstacles=[(1.0, 0.0, 0.5), (-1.0, 2.0, 1.0)], goal=(3.0, 4.0))
    _, info = env.reset(seed=0, options={"state": [0.0, 0.0, 1.0, 1.0]})
    np.testing.assert_allclose(info["constraint_values"], [0.5 - 1.0, 1.0 - np.sqrt(5.0)])
    assert info["violation"] is False
    assert info["goal_distance"] == pytest.approx(5.0)
    _, reward, *_, info = env.step(np.zeros(2))
    assert reward == pytest.approx(-info["goal_distance"])
    _, info = env.reset(options={"state": [1.2, 0.1, 0.0, 0.0]})
    assert info["violation"] is True
    assert info["constraint_values"][0] == pytest.approx(0.5 - np.hypot(0.2, 0.1))


def test_start_distribution() -> None:
    env = ObstacleNavigationEnv(start=(1.0, -1.0), start_std=0.05)
    starts = np.array([env.reset(seed=s)[1]["state"] for s in range(300)])
    np.testing.assert_allclose(starts[:, :2].mean(axis=0), [1.0, -1.0], atol=0.01)
    np.testing.assert_allclose(starts[:, :2].std(axis=0), 0.05, rtol=0.15)
    np.testing.assert_array_equal(starts[:, 2:], 0.0)  # starts at rest
