"""Safe-PILCO's swimmer: gymnasium's MuJoCo ``Swimmer-v5`` with joint-angle limits.

The physics, the reward and the action bounds are gymnasium's (``Swimmer-v5``: three links in a
viscous fluid, two actuated joints, ``dt = 0.04 s``, actions in ``[-1, 1]²``). This wrapper only

* returns a float64 observation that includes the forward position (PILCO's cost needs it)::

      x = [x_tip, θ_body, φ1, φ2, ẋ_tip, ẏ_tip, θ̇_body, φ̇1, φ̇2]          (9,)

  (``qpos[0], qpos[2:], qvel``; the lateral position ``qpos[1]`` does not enter the dynamics and is
  left out, as in Safe-PILCO's 9-dimensional swimmer);
* reports the joint-angle limits as constraints, ``g(x) = |φ_i| − φ_max ≤ 0`` safe, in
  ``info["constraint_values"]`` and ``info["violation"]``, with ``φ_max = 95°`` by default
  (the model's mechanical range is ±100°).

It needs the optional extra ``pip install 'safe-pilco[mujoco]'`` (the ``mujoco`` bindings); without
it, making the environment raises an :class:`ImportError` that says so. Registered as
``SafePilco/SafeSwimmer-v0`` (25 decisions of two physics steps each in the ``safe-swimmer``
experiment).
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._common import FloatArray, constraint_info

__all__ = ["SafeSwimmerEnv", "make_safe_swimmer"]

#: index of the two joint angles φ1, φ2 in the observation
JOINT_DIMS: tuple[int, int] = (2, 3)


def _swimmer_v5(**kwargs: Any) -> gym.Env:
    try:
        import mujoco  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            "SafePilco/SafeSwimmer-v0 needs MuJoCo: pip install 'safe-pilco[mujoco]' "
            f"(import mujoco failed: {exc})"
        ) from exc
    from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv

    return SwimmerEnv(exclude_current_positions_from_observation=False, **kwargs)


class SafeSwimmerEnv(gym.Wrapper[FloatArray, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """gymnasium's ``Swimmer-v5`` with the forward position observed and joint-angle limits.

    Args:
        joint_limit_deg: the safe joint range ``|φ_i| <= joint_limit_deg`` (degrees, in (0, 100]).
        reset_noise_scale: half-width of gymnasium's uniform noise on the initial ``qpos, qvel``.
        render_mode: passed to gymnasium's environment (``"rgb_array"`` needs an OpenGL context).
    """

    def __init__(
        self,
        joint_limit_deg: float = 95.0,
        reset_noise_scale: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        if not 0.0 < float(joint_limit_deg) <= 100.0:
            raise ValueError(
                f"joint_limit_deg: expected a value in (0, 100], got {joint_limit_deg}"
            )
        if not float(reset_noise_scale) >= 0.0:
            raise ValueError(f"reset_noise_scale: expected >= 0, got {reset_noise_scale}")
        gym.utils.RecordConstructorArgs.__init__(
            self, joint_limit_deg=joint_limit_deg, reset_noise_scale=reset_noise_scale
        )
        gym.Wrapper.__init__(
            self, _swimmer_v5(reset_noise_scale=reset_noise_scale, render_mode=render_mode)
        )
        self.joint_limit = math.radians(float(joint_limit_deg))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(9,), dtype=np.float64)

    def observation(self) -> FloatArray:
        data = self.env.unwrapped.data  # type: ignore[attr-defined]
        qpos = np.asarray(data.qpos, dtype=np.float64)
        qvel = np.asarray(data.qvel, dtype=np.float64)
        return np.concatenate([qpos[:1], qpos[2:], qvel])

    def constraint_values(self, obs: FloatArray) -> FloatArray:
        """``g = |φ| − φ_max`` for the two joints, ``(2,)``; ``<= 0`` is safe."""
        return np.abs(obs[list(JOINT_DIMS)]) - self.joint_limit

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        _, info = self.env.reset(seed=seed, options=options)
        obs = self.observation()
        return obs, {**info, **constraint_info(self.constraint_values(obs))}

    def step(self, action: Any) -> tuple[FloatArray, SupportsFloat, bool, bool, dict[str, Any]]:
        applied = np.clip(
            np.asarray(action, dtype=np.float64).reshape(-1),
            self.action_space.low,
            self.action_space.high,
        )
        _, reward, terminated, truncated, info = self.env.step(applied.astype(np.float32))
        obs = self.observation()
        info = {
            **info,
            "applied_action": applied,
            **constraint_info(self.constraint_values(obs)),
        }
        return obs, float(reward), terminated, truncated, info


def make_safe_swimmer(**kwargs: Any) -> SafeSwimmerEnv:
    """Entry point of ``SafePilco/SafeSwimmer-v0``."""
    return SafeSwimmerEnv(**kwargs)
