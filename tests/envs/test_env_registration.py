"""Tests of envs/__init__.py: gymnasium registration under the SafePilco namespace."""

from __future__ import annotations

import importlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
import safe_pilco_envs

EXPECTED = {
    "SafePilco/CartPoleSwingUp-v0": 40,
    "SafePilco/CartDoublePendulum-v0": 100,
    "SafePilco/PendulumSwingUp-v0": 40,
    "SafePilco/Unicycle-v0": 67,
    "SafePilco/LinearCars-v0": 25,
    "SafePilco/ObstacleNavigation-v0": 40,
    "SafePilco/MountainCarFixedStart-v0": 999,
    "SafePilco/PendulumFixedStart-v0": 200,
    "SafePilco/SafeSwimmer-v0": 1000,
}


def test_all_ids_registered_with_their_horizons() -> None:
    assert set(safe_pilco_envs.ENV_IDS) == set(EXPECTED)
    for env_id, steps in EXPECTED.items():
        spec = gym.spec(env_id)
        assert spec.namespace == "SafePilco"
        assert spec.max_episode_steps == steps
        assert isinstance(spec.entry_point, str)
        assert spec.entry_point.startswith("safe_pilco_envs.")


def test_registering_again_is_silent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        safe_pilco_envs.register_envs()
        importlib.reload(safe_pilco_envs)
    assert set(safe_pilco_envs.ENV_IDS) <= set(gym.registry)


@pytest.mark.parametrize("env_id", sorted(set(EXPECTED) - {"SafePilco/MountainCarFixedStart-v0"}))
def test_episodes_truncate_at_the_registered_horizon(env_id: str) -> None:
    # zero actions; the unicycle falls (and terminates) before 67 steps, so use its option
    if "Swimmer" in env_id:
        pytest.importorskip("mujoco", reason="the swimmer needs the optional extra [mujoco]")
    kwargs = {"terminate_on_fall": False} if "Unicycle" in env_id else {}
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape)
    for t in range(1, EXPECTED[env_id] + 1):
        _, reward, terminated, truncated, _ = env.step(zero)
        assert isinstance(reward, float)
        assert not terminated
        assert truncated == (t == EXPECTED[env_id])


def test_module_prefixed_id_imports_and_makes() -> None:
    # gymnasium's "module:id" syntax imports safe_pilco_envs first (no explicit import needed)
    env = gym.make("safe_pilco_envs:SafePilco/LinearCars-v0")
    assert env.spec is not None and env.spec.id == "SafePilco/LinearCars-v0"
    assert isinstance(env.unwrapped, safe_pilco_envs.LinearCarsEnv)
