"""Tests of envs/cartpole.py (SafePilco/CartPoleSwingUp-v0)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from safe_pilco_envs import CartPoleSwingUpEnv, PendulumSwingUpEnv

ENV_ID = "SafePilco/CartPoleSwingUp-v0"


def test_check_env_raw(strict_check_env) -> None:
    strict_check_env(CartPoleSwingUpEnv())
    strict_check_env(CartPoleSwingUpEnv(x_limit=1.0))


def test_check_env_registered(strict_check_env) -> None:
    strict_check_env(gym.make(ENV_ID).unwrapped)
    strict_check_env(gym.make(ENV_ID))


def test_seeding(assert_seeding_reproducible) -> None:
    assert_seeding_reproducible(gym.make(ENV_ID))


def test_render(assert_render_ok) -> None:
    assert_render_ok(gym.make(ENV_ID, render_mode="rgb_array", x_limit=1.0))


def test_spaces_and_parameters() -> None:
    env = gym.make(ENV_ID).unwrapped
    assert env.action_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.high, [10.0])
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float64
    assert (env.cart_mass, env.pole_mass, env.pole_length, env.friction, env.gravity) == (
        0.5,
        0.5,
        0.5,
        0.1,
        9.82,
    )
    assert env.dt == 0.1
    np.testing.assert_array_equal(env.obs_noise_std, 0.01)


def _dedt(env: CartPoleSwingUpEnv, z: np.ndarray, u: np.ndarray, h: float = 1e-6) -> float:
    f = env.dynamics(z, u)
    return (env.energy(z + h * f) - env.energy(z - h * f)) / (2.0 * h)


def test_power_balance_of_the_dynamics() -> None:
    # dE/dt = (u - b x_dot) x_dot at arbitrary states: the ODE is consistent with the
    # Lagrangian energy of a uniform rod on a cart (friction and input included)
    env = CartPoleSwingUpEnv()
    rng = np.random.default_rng(0)
    for _ in range(20):
        z = rng.normal(size=4) * [1.0, 2.0, 4.0, 3.0]
        u = rng.uniform(-10.0, 10.0, size=1)
        power = (u[0] - env.friction * z[1]) * z[1]
        assert _dedt(env, z, u) == pytest.approx(power, rel=1e-6, abs=1e-6)


def _energy_drift(env: CartPoleSwingUpEnv, z0: list[float], seconds: float) -> float:
    z = np.array(z0, dtype=np.float64)
    e0 = env.energy(z)
    drift = 0.0
    for _ in range(round(seconds / env.dt)):
        z = env.transition(z, np.zeros(1))
        drift = max(drift, abs(env.energy(z) - e0))
    return drift


def test_energy_conservation_without_friction_and_input() -> None:
    # vigorous motion (the pole whirls over the top) for 5 s. RK4's global error is O(h^4):
    # with h = 0.01 s and angular rates ~ 5 rad/s, (h * omega)^4 ~ 6e-6, so the drift must be far
    # below 1e-4 J (energy scale m g l / 2 = 1.2 J); halving the step must shrink it ~16-fold,
    # which shows that what remains is integration error, not a non-conservative model.
    z0 = [0.0, 1.0, 3.0, 2.0]
    fine = _energy_drift(CartPoleSwingUpEnv(friction=0.0), z0, 5.0)
    coarse = _energy_drift(CartPoleSwingUpEnv(friction=0.0, n_substeps=5), z0, 5.0)
    assert fine < 1e-4
    assert coarse / fine > 10.0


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
