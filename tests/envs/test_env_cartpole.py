"""Tests of envs/cartpole.py (SafePilco/CartPoleSwingUp-v0)."""

from __future__ import annotations

import numpy as np
import pytest
from safe_pilco_envs import CartPoleSwingUpEnv, PendulumSwingUpEnv


def test_heavy_cart_limit_is_the_pendulum() -> None:
    # with an immovable cart the pole is a rod pendulum: theta_ddot = -3 g sin(theta) / (2 l)
    cart = CartPoleSwingUpEnv(cart_mass=1e12, friction=0.0, pole_length=0.5)
    pend = PendulumSwingUpEnv(length=0.5, friction=0.0)
    for th, dth in [(0.3, 0.0), (2.0, 1.0), (-1.0, -3.0)]:
        cart_dd = cart.dynamics([0.0, 0.0, dth, th], [0.0])[2]
        pend_dd = pend.dynamics([dth, th], [0.0])[0]
        assert cart_dd == pytest.approx(pend_dd, rel=1e-9)


def test_equilibria() -> None:
    env = CartPoleSwingUpEnv()
    np.testing.assert_allclose(env.dynamics([0.3, 0.0, 0.0, 0.0], [0.0]), 0.0, atol=1e-12)
    np.testing.assert_allclose(env.dynamics([0.3, 0.0, 0.0, np.pi], [0.0]), 0.0, atol=1e-12)


def test_reward_is_pilco_saturating_cost_of_tip_distance() -> None:
    env = CartPoleSwingUpEnv()
    upright = np.array([0.0, 0.0, 0.0, np.pi])
    assert env.reward(upright, np.zeros(1), upright) == pytest.approx(0.0, abs=1e-12)
    down = np.zeros(4)  # tip 2 l = 1 m below the target
    assert env.reward(down, np.zeros(1), down) == pytest.approx(-(1.0 - np.exp(-8.0)))
    shifted = np.array([0.25, 0.0, 0.0, np.pi])  # d = 0.25 m = one width
    assert env.reward(shifted, np.zeros(1), shifted) == pytest.approx(-(1.0 - np.exp(-0.5)))


def test_cart_position_constraint() -> None:
    env = CartPoleSwingUpEnv(x_limit=1.5, obs_noise_std=0.0)
    _, info = env.reset(seed=0, options={"state": [1.2, 0.0, 0.0, 0.0]})
    np.testing.assert_allclose(info["constraint_values"], [1.2 - 1.5, -1.5 - 1.2])
    assert info["violation"] is False
    _, info = env.reset(options={"state": [-1.7, 0.0, 0.0, 0.0]})
    np.testing.assert_allclose(info["constraint_values"], [-3.2, 0.2])
    assert info["violation"] is True
    _, info = CartPoleSwingUpEnv().reset(seed=0)
    assert "constraint_values" not in info and "violation" not in info


def test_terminate_on_violation() -> None:
    env = CartPoleSwingUpEnv(x_limit=0.05, terminate_on_violation=True)
    env.reset(seed=0, options={"state": [0.0, 0.0, 0.0, 0.0]})
    terminated = False
    for _ in range(10):
        _, _, terminated, _, info = env.step(np.array([10.0]))
        if terminated:
            break
    assert terminated and info["violation"]
