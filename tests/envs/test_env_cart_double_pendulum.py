"""Tests of envs/cart_double_pendulum.py (SafePilco/CartDoublePendulum-v0)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from safe_pilco_envs import CartDoublePendulumEnv, CartPoleSwingUpEnv

ENV_ID = "SafePilco/CartDoublePendulum-v0"


def test_check_env_raw(strict_check_env) -> None:
    strict_check_env(CartDoublePendulumEnv())


def test_check_env_registered(strict_check_env) -> None:
    strict_check_env(gym.make(ENV_ID).unwrapped)
    strict_check_env(gym.make(ENV_ID))


def test_seeding(assert_seeding_reproducible) -> None:
    assert_seeding_reproducible(gym.make(ENV_ID))


def test_render(assert_render_ok) -> None:
    assert_render_ok(gym.make(ENV_ID, render_mode="rgb_array"))


def test_spaces_and_parameters() -> None:
    env = gym.make(ENV_ID).unwrapped
    np.testing.assert_array_equal(env.action_space.high, [20.0])
    assert env.observation_space.shape == (6,) and env.observation_space.dtype == np.float64
    assert env.cart_mass == 0.5 and env.link_masses == (0.5, 0.5)
    assert env.link_lengths == (0.6, 0.6) and env.friction == 0.1 and env.gravity == 9.82
    assert env.dt == 0.05


def test_power_balance_of_the_dynamics() -> None:
    env = CartDoublePendulumEnv()
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(20):
        z = rng.normal(size=6) * [1.0, 2.0, 4.0, 4.0, 3.0, 3.0]
        u = rng.uniform(-20.0, 20.0, size=1)
        f = env.dynamics(z, u)
        dedt = (env.energy(z + h * f) - env.energy(z - h * f)) / (2.0 * h)
        power = (u[0] - env.friction * z[1]) * z[1]
        assert dedt == pytest.approx(power, rel=1e-6, abs=1e-5)


def _energy_drift(env: CartDoublePendulumEnv, z0: list[float], seconds: float) -> float:
    z = np.array(z0, dtype=np.float64)
    e0 = env.energy(z)
    drift = 0.0
    for _ in range(round(seconds / env.dt)):
        z = env.transition(z, np.zeros(1))
        drift = max(drift, abs(env.energy(z) - e0))
    return drift


def test_energy_conservation_without_friction_and_input() -> None:
    # 5 s of chaotic motion with both links whirling. RK4 with h = 0.0025 s: angular rates reach
    # ~15 rad/s, (h * omega)^4 ~ 2e-6, times the energy scale (~4 J) and the number of steps
    # gives a bound of order 1e-4 J; we require < 1e-4 J and the ~16-fold reduction per halving
    # of the step that identifies the remainder as integration error.
    z0 = [0.0, 1.0, 3.0, -2.0, 2.0, 2.5]
    fine = _energy_drift(CartDoublePendulumEnv(friction=0.0), z0, 5.0)
    coarse = _energy_drift(CartDoublePendulumEnv(friction=0.0, n_substeps=10), z0, 5.0)
    assert fine < 1e-4
    assert coarse / fine > 10.0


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
