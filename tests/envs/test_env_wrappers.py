"""Tests of envs/wrappers.py (fixed-start wrappers of gymnasium's own environments)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from safe_pilco_envs import MountainCarFixedStart, PendulumFixedStart

MC_ID = "SafePilco/MountainCarFixedStart-v0"
PD_ID = "SafePilco/PendulumFixedStart-v0"


@pytest.mark.parametrize("env_id", [MC_ID, PD_ID])
def test_unwrapped_is_gymnasiums_env(env_id: str) -> None:
    # (test_env_contract.py checks it with check_env)
    env = gym.make(env_id)
    assert type(env.unwrapped).__module__.startswith("gymnasium.envs.classic_control")


@pytest.mark.parametrize("env_id", [MC_ID, PD_ID])
def test_human_render_mode_is_refused(env_id: str) -> None:
    with pytest.raises(ValueError, match="rgb_array"):
        gym.make(env_id, render_mode="human")


def test_mountain_car_fixed_start_and_state_access() -> None:
    env = gym.make(MC_ID)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        assert obs.dtype == np.float64
        np.testing.assert_array_equal(obs, [-0.5, 0.0])
        np.testing.assert_array_equal(env.unwrapped.state, [-0.5, 0.0])
        np.testing.assert_array_equal(info["state"], obs)
    wrapper = env.get_wrapper_attr("state")
    np.testing.assert_array_equal(wrapper, [-0.5, 0.0])
    obs, _reward, terminated, truncated, info = env.step(np.array([1.0]))
    np.testing.assert_allclose(obs, np.asarray(env.unwrapped.state, dtype=np.float64))
    assert obs[1] > 0.0  # pushed to the right
    assert not terminated and not truncated


def test_mountain_car_gaussian_start_within_bounds() -> None:
    env = gym.make(MC_ID, init_state=(-0.5, 0.0), init_std=(0.1, 0.01))
    starts = np.array([env.reset(seed=s)[0] for s in range(300)])
    np.testing.assert_allclose(starts.mean(axis=0), [-0.5, 0.0], atol=0.02)
    np.testing.assert_allclose(starts[:, 0].std(), 0.1, rtol=0.15)
    assert np.all(starts[:, 1] <= 0.07) and np.all(starts[:, 1] >= -0.07)


def test_pendulum_starts_hanging_down() -> None:
    env = gym.make(PD_ID)
    starts = np.array([env.reset(seed=s)[0] for s in range(300)])
    np.testing.assert_allclose(starts.mean(axis=0), [np.pi, 0.0], atol=0.01)
    np.testing.assert_allclose(starts.std(axis=0), 0.05, rtol=0.15)


def test_pendulum_observations_follow_the_true_state() -> None:
    env = gym.make(PD_ID, observation="trig")
    obs, info = env.reset(seed=0, options={"state": [np.pi - 0.2, 0.5]})
    np.testing.assert_allclose(obs, [np.cos(np.pi - 0.2), np.sin(np.pi - 0.2), 0.5])
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([2.0]))
        theta, theta_dot = env.unwrapped.state
        np.testing.assert_allclose(obs, [np.cos(theta), np.sin(theta), theta_dot])
        np.testing.assert_allclose(info["state"], [theta, theta_dot])
    state_env = gym.make(PD_ID)
    obs, _ = state_env.reset(seed=0, options={"state": [1.0, -2.0]})
    np.testing.assert_array_equal(obs, [1.0, -2.0])


def test_set_state_and_invalid_arguments() -> None:
    env = gym.make(PD_ID)
    env.reset(seed=0)
    pend = env.unwrapped
    wrapper = env.env.env.env  # TimeLimit -> OrderEnforcing -> PassiveEnvChecker -> wrapper
    assert isinstance(wrapper, PendulumFixedStart)
    wrapper.set_state([0.1, 0.2])
    np.testing.assert_array_equal(pend.state, [0.1, 0.2])
    with pytest.raises(ValueError):
        gym.make(PD_ID, observation="pixels")
    assert isinstance(gym.make(MC_ID).env.env.env, MountainCarFixedStart)
