"""Tests of envs/swimmer.py (gymnasium's MuJoCo Swimmer-v5 with joint-angle limits)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("mujoco", reason="the swimmer needs the optional extra [mujoco]")

ENV_ID = "SafePilco/SafeSwimmer-v0"


def test_observation_is_gymnasiums_state_with_the_forward_position() -> None:
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=3)
    assert obs.shape == (9,) and obs.dtype == np.float64
    data = env.unwrapped.data
    np.testing.assert_array_equal(obs[0], data.qpos[0])
    np.testing.assert_array_equal(obs[1:4], data.qpos[2:])
    np.testing.assert_array_equal(obs[4:], data.qvel)
    assert info["x_position"] == pytest.approx(obs[0])
    # gymnasium's reset noise is uniform on ±0.1
    assert np.all(np.abs(obs) <= 0.1 + 1e-12)


def test_joint_limit_constraint_values_and_violation() -> None:
    env = gym.make(ENV_ID, joint_limit_deg=60.0)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(info["constraint_values"], np.abs(obs[2:4]) - math.radians(60.0))
    assert not info["violation"]
    # a constant full torque bends both joints to the mechanical stop (±100°): past 60°
    for _ in range(40):
        obs, _r, _te, _tr, info = env.step(np.ones(2))
    np.testing.assert_allclose(info["constraint_values"], np.abs(obs[2:4]) - math.radians(60.0))
    assert np.all(np.abs(obs[2:4]) > math.radians(60.0)) and info["violation"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"joint_limit_deg": 0.0}, "joint_limit_deg"), ({"reset_noise_scale": -1.0}, "reset_noise")],
)
def test_bad_arguments(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make(ENV_ID, **kwargs)
