"""Safe-PILCO's two cars at a crossing (``SafePilco/LinearCars-v0``)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ._common import Canvas, FloatArray, LinearEnv

__all__ = ["LinearCarsEnv"]


class LinearCarsEnv(LinearEnv):
    """Two cars approaching a crossing on perpendicular roads (Safe-PILCO's linear benchmark).

    Car 1 drives along road 1 and is controlled by an acceleration force; car 2 drives along
    road 2 at constant speed. The crossing is the square ``|x1| < 1, |x2| < 1`` (both coordinates
    are measured along the respective road, ``0`` at the centre of the crossing). It is unsafe for
    both cars to be inside the crossing at the same time.

    State (= observation order): ``x1`` [m], ``v1`` [m/s], ``x2`` [m], ``v2`` [m/s].
    Action: force on car 1 ``u`` [N], ``|u| <= max_force`` (clipped; default 0.4 N).

    Dynamics (exactly linear, discrete time, :attr:`A` and :attr:`B`, ``x' = A x + B u``)::

        x1' = x1 + dt v1
        v1' = v1 - (b dt / M) v1 + (dt / M) u
        x2' = x2 + dt v2
        v2' = v2

    Parameters (constructor arguments): ``dt`` = 0.5 s, ``mass`` M = 1 kg, ``friction``
    b = 0.001 N s/m, ``max_force`` = 0.4 N.

    Episode settings: horizon 25 steps (12.5 s), no termination (``terminate_on_violation=True``
    ends the episode at the first violation). Initial state ``(-6, 1, -5, 1) + N(0, 0.03^2 I)``
    (``init_mean``, ``init_std``); no measurement noise by default (``obs_noise_std`` = 0).

    Reward: the progress of car 1 over the step, ``x1' - x1`` [m] (``= dt v1``).

    Constraint: one value, ``g = min(1 - |x1|, 1 - |x2|)`` [m]; ``g > 0`` exactly when both cars
    are strictly inside the crossing (``info["violation"]``).

    Example:
        >>> import numpy as np
        >>> env = LinearCarsEnv()
        >>> state, info = env.reset(seed=0)
        >>> state.shape, state.dtype, env.action_space.shape
        ((4,), dtype('float64'), (1,))
        >>> state, reward, terminated, truncated, info = env.step(np.zeros(1))
        >>> state.shape, isinstance(reward, float), terminated, truncated
        ((4,), True, False, False)
        >>> bool(np.allclose(info["applied_action"], 0.0))
        True
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 2}
    state_names: ClassVar[tuple[str, ...]] = ("x1", "v1", "x2", "v2")
    render_size: ClassVar[tuple[int, int]] = (400, 400)
    #: half-width of the crossing [m]
    crossing_half_width: ClassVar[float] = 1.0

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        dt: float = 0.5,
        mass: float = 1.0,
        friction: float = 0.001,
        max_force: float = 0.4,
        init_mean: ArrayLike = (-6.0, 1.0, -5.0, 1.0),
        init_std: ArrayLike = 0.03,
        obs_noise_std: ArrayLike = 0.0,
        terminate_on_violation: bool = False,
    ) -> None:
        super().__init__(
            dt=dt,
            action_high=[max_force],
            init_mean=init_mean,
            init_std=init_std,
            obs_noise_std=obs_noise_std,
            terminate_on_violation=terminate_on_violation,
            render_mode=render_mode,
        )
        if mass <= 0.0:
            raise ValueError(f"mass must be positive, got {mass}")
        self.mass = float(mass)
        self.friction = float(friction)
        self.max_force = float(max_force)
        self.A = np.array(
            [
                [1.0, self.dt, 0.0, 0.0],
                [0.0, 1.0 - self.friction * self.dt / self.mass, 0.0, 0.0],
                [0.0, 0.0, 1.0, self.dt],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        self.B = np.array([[0.0], [self.dt / self.mass], [0.0], [0.0]])

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        return float(next_state[0] - state[0])

    def constraint_values(self, state: ArrayLike) -> FloatArray:
        x1, _, x2, _ = np.asarray(state, dtype=np.float64)
        w = self.crossing_half_width
        return np.array([min(w - abs(x1), w - abs(x2))])

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        span = 8.0
        canvas = Canvas(
            *canvas_size, x_range=(-span, span), y_center=0.0, background=(150, 200, 140)
        )
        w = self.crossing_half_width
        canvas.rect(-span, -w, span, w, (110, 110, 110))  # road 1 (horizontal)
        canvas.rect(-w, -span, w, span, (110, 110, 110))  # road 2 (vertical)
        g = self.constraint_values(state)[0]
        canvas.rect(-w, -w, w, w, (220, 90, 90) if g > 0 else (140, 140, 140))
        x1, x2 = float(state[0]), float(state[2])
        canvas.rect(x1 - 0.4, -0.3, x1 + 0.4, 0.3, (40, 60, 200))  # car 1 drives along +x
        canvas.rect(-0.3, x2 - 0.4, 0.3, x2 + 0.4, (230, 200, 30))  # car 2 drives along +y
        return canvas
