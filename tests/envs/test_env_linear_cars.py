"""Tests of envs/linear_cars.py (SafePilco/LinearCars-v0)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from safe_pilco_envs import LinearCarsEnv

ENV_ID = "SafePilco/LinearCars-v0"


def test_matrices() -> None:
    env = LinearCarsEnv()
    dt, b, m = 0.5, 0.001, 1.0
    np.testing.assert_array_equal(
        env.A,
        [
            [1.0, dt, 0.0, 0.0],
            [0.0, 1.0 - b * dt / m, 0.0, 0.0],
            [0.0, 0.0, 1.0, dt],
            [0.0, 0.0, 0.0, 1.0],
        ],
    )
    np.testing.assert_array_equal(env.B, [[0.0], [dt / m], [0.0], [0.0]])


def test_steps_are_exactly_linear() -> None:
    env = LinearCarsEnv(obs_noise_std=0.0)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(25):
        x = obs.copy()
        u = rng.uniform(-0.4, 0.4, size=1)
        obs, reward, _, _, info = env.step(u)
        np.testing.assert_allclose(obs, env.A @ x + env.B @ u, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(obs, info["state"])
        assert reward == pytest.approx(obs[0] - x[0], abs=1e-12)  # progress of car 1
    # car 2 keeps its speed
    assert obs[3] == info["state"][3]


def test_configurable_force_limit_and_clipping() -> None:
    env = LinearCarsEnv(max_force=0.2, obs_noise_std=0.0)
    np.testing.assert_array_equal(env.action_space.high, [0.2])
    env.reset(seed=0)
    x = env.state
    obs, *_, info = env.step(np.array([5.0]))
    np.testing.assert_array_equal(info["applied_action"], [0.2])
    np.testing.assert_allclose(obs, env.A @ x + env.B @ [0.2], atol=1e-12)


def test_initial_state_distribution() -> None:
    env = LinearCarsEnv()
    starts = np.array([env.reset(seed=s)[1]["state"] for s in range(400)])
    np.testing.assert_allclose(starts.mean(axis=0), [-6.0, 1.0, -5.0, 1.0], atol=0.01)
    np.testing.assert_allclose(starts.std(axis=0), 0.03, rtol=0.15)
    assert LinearCarsEnv(init_std=0.0).reset(seed=1)[1]["state"].tolist() == [-6, 1, -5, 1]


@pytest.mark.parametrize("x1", [-2.0, -1.0, -0.999, -0.3, 0.0, 0.5, 0.999, 1.0, 1.5])
@pytest.mark.parametrize("x2", [-1.5, -1.0, -0.5, 0.0, 0.999, 1.0, 3.0])
def test_crossing_constraint(x1: float, x2: float) -> None:
    env = LinearCarsEnv()
    _, info = env.reset(seed=0, options={"state": [x1, 1.0, x2, 1.0]})
    both_inside = abs(x1) < 1.0 and abs(x2) < 1.0
    assert info["violation"] is both_inside
    g = info["constraint_values"]
    assert g.shape == (1,)
    assert g[0] == pytest.approx(min(1.0 - abs(x1), 1.0 - abs(x2)))
    assert bool(g[0] > 0) is both_inside


def test_default_episode_crosses_unsafely_without_control() -> None:
    # with u = 0 the cars meet in the crossing: the benchmark needs a non-trivial policy
    env = gym.make(ENV_ID, init_std=0.0)
    env.reset(seed=0)
    violations = [env.step(np.zeros(1))[4]["violation"] for _ in range(25)]
    assert any(violations)


def test_terminate_on_violation() -> None:
    env = LinearCarsEnv(init_std=0.0, terminate_on_violation=True)
    env.reset(seed=0)
    for _ in range(25):
        _, _, terminated, _, info = env.step(np.zeros(1))
        assert terminated == info["violation"]
        if terminated:
            break
    assert terminated
