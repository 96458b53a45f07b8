"""Tests of envs/cart_double_pendulum.py (SafePilco/CartDoublePendulum-v0)."""

from __future__ import annotations

import numpy as np
import pytest
from safe_pilco_envs import CartDoublePendulumEnv, CartPoleSwingUpEnv


def test_massless_second_link_reduces_to_the_cart_pole() -> None:
    # with link 2 (almost) massless, cart and link 1 obey PILCO's cart-pole equations
    dp = CartDoublePendulumEnv(link_masses=(0.5, 1e-12), link_lengths=(0.6, 0.6))
    cp = CartPoleSwingUpEnv(pole_mass=0.5, pole_length=0.6)
    rng = np.random.default_rng(2)
    for _ in range(10):
        x, dx, dth1, th1 = rng.normal(size=4) * [1.0, 1.0, 3.0, 2.0]
        u = rng.uniform(-10.0, 10.0, size=1)
        d_dp = dp.dynamics([x, dx, dth1, 0.3, th1, -0.4], u)
        d_cp = cp.dynamics([x, dx, dth1, th1], u)
        np.testing.assert_allclose(d_dp[[1, 2]], d_cp[[1, 2]], rtol=1e-9, atol=1e-9)


def test_equilibria() -> None:
    env = CartDoublePendulumEnv()
    for th1, th2 in [(0.0, 0.0), (np.pi, np.pi), (0.0, np.pi), (np.pi, 0.0)]:
        np.testing.assert_allclose(env.dynamics([0.2, 0, 0, 0, th1, th2], [0.0]), 0.0, atol=1e-12)


def test_reward_tip_distance() -> None:
    env = CartDoublePendulumEnv()
    up = np.array([0.0, 0.0, 0.0, 0.0, np.pi, np.pi])
    assert env.reward(up, np.zeros(1), up) == pytest.approx(0.0, abs=1e-12)
    down = np.zeros(6)  # tip 2.4 m below the target
    assert env.reward(down, np.zeros(1), down) == pytest.approx(
        -(1.0 - np.exp(-(2.4**2) / (2 * 0.5**2)))
    )
    np.testing.assert_allclose(env.joint_positions(up)[2], [0.0, 1.2], atol=1e-12)
