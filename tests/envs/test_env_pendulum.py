"""Tests of envs/pendulum.py (SafePilco/PendulumSwingUp-v0)."""

from __future__ import annotations

import numpy as np
import pytest
from safe_pilco_envs import PendulumSwingUpEnv


def test_dynamics_formula() -> None:
    env = PendulumSwingUpEnv()
    # theta_ddot = (u - b theta_dot - m g l sin(theta) / 2) / (m l^2 / 3)
    d = env.dynamics([0.5, 1.0], [2.0])
    assert d[1] == 0.5
    assert d[0] == pytest.approx(3.0 * (2.0 - 0.01 * 0.5 - 0.5 * 9.82 * np.sin(1.0)))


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
