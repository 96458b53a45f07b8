"""Tests of envs/pendulum.py (SafePilco/PendulumSwingUp-v0)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from safe_pilco_envs import PendulumSwingUpEnv

ENV_ID = "SafePilco/PendulumSwingUp-v0"


def test_check_env_raw(strict_check_env) -> None:
    strict_check_env(PendulumSwingUpEnv())


def test_check_env_registered(strict_check_env) -> None:
    strict_check_env(gym.make(ENV_ID).unwrapped)
    strict_check_env(gym.make(ENV_ID))


def test_seeding(assert_seeding_reproducible) -> None:
    assert_seeding_reproducible(gym.make(ENV_ID))


def test_render(assert_render_ok) -> None:
    assert_render_ok(gym.make(ENV_ID, render_mode="rgb_array"))


def test_spaces_and_parameters() -> None:
    env = gym.make(ENV_ID).unwrapped
    np.testing.assert_array_equal(env.action_space.high, [2.5])
    assert env.observation_space.shape == (2,) and env.observation_space.dtype == np.float64
    assert (env.mass, env.length, env.friction, env.gravity, env.dt) == (1.0, 1.0, 0.01, 9.82, 0.1)


def test_dynamics_formula() -> None:
    env = PendulumSwingUpEnv()
    # theta_ddot = (u - b theta_dot - m g l sin(theta) / 2) / (m l^2 / 3)
    d = env.dynamics([0.5, 1.0], [2.0])
    assert d[1] == 0.5
    assert d[0] == pytest.approx(3.0 * (2.0 - 0.01 * 0.5 - 0.5 * 9.82 * np.sin(1.0)))


def test_power_balance_of_the_dynamics() -> None:
    env = PendulumSwingUpEnv()
    rng = np.random.default_rng(3)
    h = 1e-6
    for _ in range(20):
        z = rng.normal(size=2) * [4.0, 3.0]
        u = rng.uniform(-2.5, 2.5, size=1)
        f = env.dynamics(z, u)
        dedt = (env.energy(z + h * f) - env.energy(z - h * f)) / (2.0 * h)
        assert dedt == pytest.approx((u[0] - env.friction * z[0]) * z[0], rel=1e-6, abs=1e-6)


def _energy_drift(env: PendulumSwingUpEnv, z0: list[float], seconds: float) -> float:
    z = np.array(z0, dtype=np.float64)
    e0 = env.energy(z)
    drift = 0.0
    for _ in range(round(seconds / env.dt)):
        z = env.transition(z, np.zeros(1))
        drift = max(drift, abs(env.energy(z) - e0))
    return drift


def test_energy_conservation_without_friction_and_input() -> None:
    # 5 s of large swings (over the top). RK4 with h = 0.01 s and omega ~ 4 rad/s:
    # (h * omega)^4 ~ 3e-6 relative per unit time at worst; we require < 1e-5 J against an energy
    # scale m g l / 2 = 4.9 J, and the ~16-fold drop per halving of the step.
    z0 = [3.0, 2.0]
    fine = _energy_drift(PendulumSwingUpEnv(friction=0.0), z0, 5.0)
    coarse = _energy_drift(PendulumSwingUpEnv(friction=0.0, n_substeps=5), z0, 5.0)
    assert fine < 1e-5
    assert coarse / fine > 10.0


def test_friction_dissipates_energy() -> None:
    env = PendulumSwingUpEnv(friction=0.5)
    z = np.array([3.0, 0.5])
    e0 = env.energy(z)
    for _ in range(10):
        z = env.transition(z, np.zeros(1))
    assert env.energy(z) < e0


def test_start_and_reward() -> None:
    env = PendulumSwingUpEnv()
    starts = np.array([env.reset(seed=s)[1]["state"] for s in range(300)])
    np.testing.assert_allclose(starts.mean(axis=0), 0.0, atol=0.03)  # hanging down at rest
    np.testing.assert_allclose(starts.std(axis=0), 0.1, rtol=0.15)
    up = np.array([0.0, np.pi])
    assert env.reward(up, np.zeros(1), up) == pytest.approx(0.0, abs=1e-12)
    down = np.zeros(2)
    assert env.reward(down, np.zeros(1), down) == pytest.approx(-(1.0 - np.exp(-8.0)))
