"""Wrappers that adapt gymnasium's own ``MountainCarContinuous-v0`` and ``Pendulum-v1`` to PILCO.

PILCO needs a known, fixed (or Gaussian-around-fixed) initial state and access to the true
state. The wrappers here do not copy the wrapped environments: the dynamics, reward and
termination stay gymnasium's. They only

* reset the wrapped environment, then overwrite its ``unwrapped.state`` with
  ``init_state + init_std * N(0, I)`` drawn from the environment's seeded ``np_random``;
* return float64 observations computed from the true state (``info["state"]`` as well), and expose
  the state via :attr:`FixedStartWrapper.state` / :meth:`FixedStartWrapper.set_state`;
* render ``render_mode="rgb_array"`` frames with numpy (gymnasium's own renderer needs pygame,
  so ``"human"`` is not offered).

Registered (on importing :mod:`safe_pilco_envs`) as ``SafePilco/MountainCarFixedStart-v0`` and
``SafePilco/PendulumFixedStart-v0`` through the entry points :func:`make_mountain_car_fixed_start`
and :func:`make_pendulum_fixed_start`.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from numpy.typing import ArrayLike, NDArray

from ._common import Canvas, FloatArray

__all__ = [
    "FixedStartWrapper",
    "MountainCarFixedStart",
    "PendulumFixedStart",
    "make_mountain_car_fixed_start",
    "make_pendulum_fixed_start",
]

_RENDER_MODES = (None, "rgb_array")


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode not in _RENDER_MODES:
        raise ValueError(
            f"render_mode must be None or 'rgb_array' (gymnasium's 'human' mode needs pygame), "
            f"got {render_mode!r}"
        )


class FixedStartWrapper(gym.Wrapper[FloatArray, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Base class: reset a classic-control env to a Gaussian around a fixed state.

    Args:
        env: the environment; its ``unwrapped`` must keep its state in ``.state``.
        init_state: mean initial state, in the wrapped environment's state convention.
        init_std: standard deviations of the initial state (``0`` gives a fixed start).
        state_low, state_high: the initial state is clipped into these bounds.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        init_state: tuple[float, ...],
        init_std: tuple[float, ...],
        state_low: ArrayLike,
        state_high: ArrayLike,
    ) -> None:
        gym.Wrapper.__init__(self, env)
        self.init_state = np.asarray(init_state, dtype=np.float64)
        self.init_std = np.broadcast_to(
            np.asarray(init_std, dtype=np.float64), self.init_state.shape
        ).copy()
        if np.any(self.init_std < 0.0):
            raise ValueError("init_std must be non-negative")
        self._state_low = np.asarray(state_low, dtype=np.float64)
        self._state_high = np.asarray(state_high, dtype=np.float64)
        self._metadata = {
            "render_modes": ["rgb_array"],
            "render_fps": env.metadata.get("render_fps", 30),
        }

    # ---- state access ----------------------------------------------------------------------
    @property
    def state(self) -> FloatArray:
        """A float64 copy of the wrapped environment's true state."""
        return np.array(self.env.unwrapped.state, dtype=np.float64)  # type: ignore[attr-defined]

    def set_state(self, state: ArrayLike) -> None:
        """Overwrite the wrapped environment's state."""
        value = np.array(state, dtype=np.float64).reshape(self.init_state.shape)
        self.env.unwrapped.state = value  # type: ignore[attr-defined]

    def observation_from_state(self, state: FloatArray) -> FloatArray:
        """The observation returned for the true ``state``."""
        return state.copy()

    # ---- gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        """Reset the wrapped env (for seeding), then move it to the fixed start distribution.

        ``options={"state": s}`` starts exactly at ``s`` instead.
        """
        options = dict(options or {})
        start = options.pop("state", None)
        _, info = self.env.reset(seed=seed, options=options or None)
        if start is None:
            noise = self.env.unwrapped.np_random.standard_normal(self.init_state.shape)
            start = np.clip(
                self.init_state + self.init_std * noise, self._state_low, self._state_high
            )
        self.set_state(start)
        state = self.state
        info = {**info, "state": state.copy()}
        return self.observation_from_state(state), info

    def step(self, action: Any) -> tuple[FloatArray, SupportsFloat, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.env.step(action)
        state = self.state
        info = {**info, "state": state.copy()}
        return self.observation_from_state(state), reward, terminated, truncated, info

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        """Draw the wrapped environment's ``state``."""
        raise NotImplementedError

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
        """An RGB ``uint8`` frame drawn with numpy when ``render_mode == "rgb_array"``."""
        if self.render_mode != "rgb_array":
            if self.render_mode is None:
                gym.logger.warn('render() called without render_mode="rgb_array"')
            return None
        state = getattr(self.env.unwrapped, "state", None)
        state = self.init_state if state is None else np.asarray(state, dtype=np.float64)
        return self.draw((400, 300), state).image()


class MountainCarFixedStart(FixedStartWrapper):
    """``MountainCarContinuous-v0`` starting from a fixed (optionally Gaussian) state.

    State and observation: ``(position [m], velocity [m/s])``, float64, within gymnasium's bounds
    ``[-1.2, 0.6] x [-0.07, 0.07]``. Default start ``(-0.5, 0)`` (the valley floor), ``init_std``
    ``(0, 0)``: a fixed start. Dynamics, reward, action space ``[-1, 1]`` and termination at the
    goal (``position >= 0.45``) are gymnasium's.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        init_state: tuple[float, float] = (-0.5, 0.0),
        init_std: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, init_state=tuple(init_state), init_std=tuple(init_std)
        )
        base = env.unwrapped
        low = np.array([base.min_position, -base.max_speed])  # type: ignore[attr-defined]
        high = np.array([base.max_position, base.max_speed])  # type: ignore[attr-defined]
        super().__init__(env, init_state, init_std, low, high)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float64)

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        base = self.env.unwrapped
        x_min, x_max = base.min_position, base.max_position  # type: ignore[attr-defined]
        canvas = Canvas(*canvas_size, x_range=(x_min - 0.05, x_max + 0.05), y_center=0.5)
        xs = np.linspace(x_min, x_max, 80)
        canvas.polyline(
            np.column_stack([xs, base._height(xs)]),  # type: ignore[attr-defined]
            (60, 60, 60),
            3,
        )
        goal = base.goal_position  # type: ignore[attr-defined]
        goal_y = float(base._height(goal))  # type: ignore[attr-defined]
        canvas.line((goal, goal_y), (goal, goal_y + 0.15), (40, 170, 40), 3)
        pos = float(state[0])
        canvas.circle(
            (pos, float(base._height(pos)) + 0.04),
            0.04,  # type: ignore[attr-defined]
            (40, 60, 200),
        )
        return canvas


class PendulumFixedStart(FixedStartWrapper):
    """``Pendulum-v1`` starting hanging down (with small Gaussian noise).

    Gymnasium's convention is kept for the state ``(theta [rad], theta_dot [rad/s])``:
    ``theta = 0`` is **upright** and ``theta = pi`` hanging down; ``theta`` is not wrapped by the
    environment. Default start ``(pi, 0)`` with ``init_std = (0.05, 0.05)``; ``theta_dot`` is
    clipped to gymnasium's ``[-8, 8]``.

    ``observation="state"`` (default) returns ``(theta, theta_dot)``; ``observation="trig"``
    returns gymnasium's ``(cos theta, sin theta, theta_dot)``; both float64. Dynamics
    (gymnasium's ``g = 10`` unless ``g`` is passed to the entry point), reward and the action space
    ``[-2, 2]`` N m are gymnasium's.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        init_state: tuple[float, float] = (np.pi, 0.0),
        init_std: tuple[float, float] = (0.05, 0.05),
        observation: str = "state",
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, init_state=tuple(init_state), init_std=tuple(init_std), observation=observation
        )
        if observation not in ("state", "trig"):
            raise ValueError(f"observation must be 'state' or 'trig', got {observation!r}")
        max_speed = float(env.unwrapped.max_speed)  # type: ignore[attr-defined]
        super().__init__(env, init_state, init_std, [-np.inf, -max_speed], [np.inf, max_speed])
        self.observation = observation
        if observation == "state":
            high = np.array([np.inf, max_speed])
        else:
            high = np.array([1.0, 1.0, max_speed])
        self.observation_space = spaces.Box(low=-high, high=high, dtype=np.float64)

    def observation_from_state(self, state: FloatArray) -> FloatArray:
        if self.observation == "state":
            return state.copy()
        return np.array([np.cos(state[0]), np.sin(state[0]), state[1]])

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        canvas = Canvas(*canvas_size, x_range=(-1.6, 1.6), y_center=0.0)
        theta = float(state[0])
        tip = (np.sin(theta), np.cos(theta))  # gymnasium: theta = 0 upright
        canvas.circle((0.0, 1.0), 0.06, (40, 170, 40), outline=2)
        canvas.line((0.0, 0.0), tip, (200, 60, 60), 10)
        canvas.circle((0.0, 0.0), 0.05, (0, 0, 0))
        return canvas


def make_mountain_car_fixed_start(
    render_mode: str | None = None,
    init_state: tuple[float, float] = (-0.5, 0.0),
    init_std: tuple[float, float] = (0.0, 0.0),
    **env_kwargs: Any,
) -> MountainCarFixedStart:
    """Entry point of ``SafePilco/MountainCarFixedStart-v0``.

    ``env_kwargs`` (e.g. ``goal_velocity``) go to gymnasium's ``Continuous_MountainCarEnv``.
    """
    _check_render_mode(render_mode)
    base = Continuous_MountainCarEnv(render_mode=render_mode, **env_kwargs)
    return MountainCarFixedStart(base, init_state=init_state, init_std=init_std)


def make_pendulum_fixed_start(
    render_mode: str | None = None,
    init_state: tuple[float, float] = (np.pi, 0.0),
    init_std: tuple[float, float] = (0.05, 0.05),
    observation: str = "state",
    **env_kwargs: Any,
) -> PendulumFixedStart:
    """Entry point of ``SafePilco/PendulumFixedStart-v0``.

    ``env_kwargs`` (e.g. ``g``) go to gymnasium's ``PendulumEnv``.
    """
    _check_render_mode(render_mode)
    base = PendulumEnv(render_mode=render_mode, **env_kwargs)
    return PendulumFixedStart(
        base, init_state=init_state, init_std=init_std, observation=observation
    )
