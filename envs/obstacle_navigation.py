"""A 2-D double-integrator robot among circular obstacles (``SafePilco/ObstacleNavigation-v0``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ._common import Canvas, FloatArray, LinearEnv, zoh_discretize

__all__ = ["ObstacleNavigationEnv"]


class ObstacleNavigationEnv(LinearEnv):
    """A point robot in the plane that must reach a goal while staying out of circular obstacles.

    The robot is a point mass with acceleration control and optional linear damping ``c``
    (a double integrator for ``c = 0``).

    State (= observation order): ``px``, ``py`` position [m]; ``vx``, ``vy`` velocity [m/s].
    Action: accelerations ``(ax, ay)`` [m/s^2], ``|a_i| <= max_accel`` per axis (clipped).

    Continuous-time dynamics (:meth:`dynamics`, matrices :attr:`A_c`, :attr:`B_c`)::

        d(px, py)/dt = (vx, vy)
        d(vx, vy)/dt = (ax, ay) - c (vx, vy)

    The transition is the **exact** zero-order-hold discretisation of this linear ODE over ``dt``
    (matrix exponential), ``x' = A x + B u`` with :attr:`A`, :attr:`B`.

    Parameters (constructor arguments): ``dt`` = 0.2 s, ``max_accel`` = 1 m/s^2, ``damping``
    c = 0 1/s, ``start`` = (0, 0) m, ``start_std`` = 0.05 m (std of both initial position
    coordinates; the robot starts at rest), ``goal`` = (4, 4) m, ``obstacles`` = [(2, 2, 0.8)]
    (a list of ``(cx, cy, radius)`` in metres; the default obstacle sits on the straight line
    from start to goal). No measurement noise by default (``obs_noise_std`` = 0).

    Episode settings: horizon 40 steps (8 s), no termination (``terminate_on_violation=True``
    ends the episode at the first violation).

    Reward: the negative Euclidean distance [m] to the goal after the step;
    ``info["goal_distance"]`` reports the same distance.

    Constraints: one per obstacle, the signed distance into the obstacle
    ``g_k = r_k - |p - c_k|`` [m] (``> 0`` strictly inside obstacle ``k``, ``<= 0`` safe).

    Example:
        >>> import numpy as np
        >>> env = ObstacleNavigationEnv()
        >>> state, info = env.reset(seed=0)
        >>> state.shape, state.dtype, env.action_space.shape
        ((4,), dtype('float64'), (2,))
        >>> state, reward, terminated, truncated, info = env.step(np.zeros(2))
        >>> state.shape, isinstance(reward, float), terminated, truncated
        ((4,), True, False, False)
        >>> bool(np.allclose(info["applied_action"], 0.0))
        True
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "vx", "vy")
    render_size: ClassVar[tuple[int, int]] = (400, 400)

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        obstacles: Sequence[tuple[float, float, float]] = ((2.0, 2.0, 0.8),),
        goal: tuple[float, float] = (4.0, 4.0),
        start: tuple[float, float] = (0.0, 0.0),
        start_std: float = 0.05,
        dt: float = 0.2,
        max_accel: float = 1.0,
        damping: float = 0.0,
        obs_noise_std: ArrayLike = 0.0,
        terminate_on_violation: bool = False,
    ) -> None:
        obs = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        if np.any(obs[:, 2] <= 0.0):
            raise ValueError("obstacle radii must be positive")
        if damping < 0.0:
            raise ValueError(f"damping must be non-negative, got {damping}")
        super().__init__(
            dt=dt,
            action_high=[max_accel, max_accel],
            init_mean=[start[0], start[1], 0.0, 0.0],
            init_std=[start_std, start_std, 0.0, 0.0],
            obs_noise_std=obs_noise_std,
            terminate_on_violation=terminate_on_violation,
            render_mode=render_mode,
        )
        #: obstacles as an ``(K, 3)`` array of ``(cx, cy, radius)`` [m]
        self.obstacles = obs
        self.goal = np.array(goal, dtype=np.float64).reshape(2)
        self.start = np.array(start, dtype=np.float64).reshape(2)
        self.max_accel = float(max_accel)
        self.damping = float(damping)
        eye = np.eye(2)
        self.A_c = np.block([[np.zeros((2, 2)), eye], [np.zeros((2, 2)), -self.damping * eye]])
        self.B_c = np.vstack([np.zeros((2, 2)), eye])
        self.A, self.B = zoh_discretize(self.A_c, self.B_c, self.dt)

    def dynamics(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        """Time derivative ``A_c x + B_c u`` of the state."""
        x = np.asarray(state, dtype=np.float64)
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        return self.A_c @ x + self.B_c @ u

    def goal_distance(self, state: ArrayLike) -> float:
        """Euclidean distance [m] from the robot to the goal."""
        p = np.asarray(state, dtype=np.float64)[:2]
        return float(np.linalg.norm(p - self.goal))

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        return -self.goal_distance(next_state)

    def constraint_values(self, state: ArrayLike) -> FloatArray:
        p = np.asarray(state, dtype=np.float64)[:2]
        return self.obstacles[:, 2] - np.linalg.norm(p - self.obstacles[:, :2], axis=1)

    def extra_info(self, state: FloatArray) -> dict[str, Any]:
        return {"goal_distance": self.goal_distance(state)}

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        pts = np.vstack([self.start, self.goal, state[None, :2], self.obstacles[:, :2]])
        r_max = float(self.obstacles[:, 2].max()) if len(self.obstacles) else 0.0
        lo = pts.min(axis=0) - r_max - 0.5
        hi = pts.max(axis=0) + r_max + 0.5
        half = 0.5 * float(max(hi - lo))
        mid = 0.5 * (lo + hi)
        canvas = Canvas(*canvas_size, x_range=(mid[0] - half, mid[0] + half), y_center=mid[1])
        for cx, cy, r in self.obstacles:
            canvas.circle((cx, cy), r, (220, 80, 80))
        canvas.circle(self.goal, 0.15, (40, 170, 40))
        p = state[:2]
        canvas.line(p, p + 0.5 * state[2:4], (120, 120, 220), 2)
        canvas.circle(p, 0.1, (40, 60, 200))
        return canvas
