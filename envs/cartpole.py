"""PILCO's cart-pole swing-up (``SafePilco/CartPoleSwingUp-v0``)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ._common import Canvas, FloatArray, ODEEnv, saturating_cost

__all__ = ["CartPoleSwingUpEnv"]


class CartPoleSwingUpEnv(ODEEnv):
    """Cart-pole swing-up with the dynamics of PILCO's cart-pole benchmark.

    A cart moves on a horizontal track; a pole hinged on the cart swings freely in the vertical
    plane. The pole is a **uniform rod** of length ``l`` and mass ``m`` (centre of mass at
    ``l / 2``, inertia ``m l^2 / 12`` about it); the cart has viscous friction ``b``. The force
    ``u`` pushes the cart; the pole starts hanging down and has to be swung up and balanced.

    State (= observation order), SI units:
        ``x`` cart position [m], ``x_dot`` cart velocity [m/s], ``theta_dot`` pole angular velocity
        [rad/s], ``theta`` pole angle [rad]; ``theta = 0`` hanging down, ``theta = pi`` upright,
        measured anticlockwise so that the pole tip is at ``(x + l sin(theta), -l cos(theta))``.
        Angles are not wrapped.

    Action: horizontal force on the cart ``u`` [N], ``|u| <= max_force`` (clipped).

    Continuous-time dynamics (:meth:`dynamics`), with ``D = 4 (M + m) - 3 m cos^2(theta)``::

        x_ddot     = (2 m l theta_dot^2 sin + 3 m g sin cos + 4 u - 4 b x_dot) / D
        theta_ddot = -(3 m l theta_dot^2 sin cos + 6 (M + m) g sin + 6 (u - b x_dot) cos) / (l D)

    (the Lagrangian equations of a uniform rod on a cart; identical to PILCO's ``dynamics_cp``).
    The energy ``E = (M + m) x_dot^2 / 2 + m l x_dot theta_dot cos / 2 + m l^2 theta_dot^2 / 6
    - m g l cos / 2`` (:meth:`energy`) obeys ``dE/dt = (u - b x_dot) x_dot``.

    Physical parameters (constructor arguments, defaults are PILCO's):
        ``cart_mass`` M = 0.5 kg, ``pole_mass`` m = 0.5 kg, ``pole_length`` l = 0.5 m,
        ``friction`` b = 0.1 N s/m, ``gravity`` g = 9.82 m/s^2.

    Episode settings:
        ``dt`` = 0.1 s sampling time (zero-order hold, RK4 with ``n_substeps`` = 10 sub-steps),
        ``max_force`` = 10 N, horizon 40 steps (registered ``max_episode_steps``), no termination.
        Initial state ``N(init_mean, diag(init_std^2))`` with ``init_mean = 0`` (hanging down at
        rest) and ``init_std = 0.1`` per dimension; measurement noise ``obs_noise_std = 0.01`` per
        dimension (PILCO's values).

    Reward: ``-(1 - exp(-d^2 / (2 * 0.25^2)))`` where ``d`` is the distance [m] of the pole tip
    ``(x + l sin(theta), -l cos(theta))`` from the upright target ``(0, l)``:
    ``d^2 = (x + l sin(theta))^2 + (l + l cos(theta))^2`` (``reward_width`` = 0.25 m).

    Constraints: with ``x_limit`` [m] set, ``info["constraint_values"] = [x - x_limit,
    -x_limit - x]`` (``<= 0`` safe) and ``info["violation"]``; without it these keys are absent.
    ``terminate_on_violation=True`` ends the episode at the first violation.

    Example:
        >>> import numpy as np
        >>> env = CartPoleSwingUpEnv()
        >>> state, info = env.reset(seed=0)
        >>> state.shape, state.dtype, env.action_space.shape
        ((4,), dtype('float64'), (1,))
        >>> state, reward, terminated, truncated, info = env.step(np.zeros(1))
        >>> state.shape, isinstance(reward, float), terminated, truncated
        ((4,), True, False, False)
        >>> bool(np.allclose(info["applied_action"], 0.0))
        True
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    state_names: ClassVar[tuple[str, ...]] = ("x", "x_dot", "theta_dot", "theta")

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        cart_mass: float = 0.5,
        pole_mass: float = 0.5,
        pole_length: float = 0.5,
        friction: float = 0.1,
        gravity: float = 9.82,
        dt: float = 0.1,
        max_force: float = 10.0,
        n_substeps: int = 10,
        init_mean: ArrayLike = 0.0,
        init_std: ArrayLike = 0.1,
        obs_noise_std: ArrayLike = 0.01,
        x_limit: float | None = None,
        terminate_on_violation: bool = False,
        reward_width: float = 0.25,
    ) -> None:
        super().__init__(
            dt=dt,
            action_high=[max_force],
            init_mean=init_mean,
            init_std=init_std,
            obs_noise_std=obs_noise_std,
            terminate_on_violation=terminate_on_violation,
            render_mode=render_mode,
            n_substeps=n_substeps,
        )
        if x_limit is not None and x_limit <= 0.0:
            raise ValueError(f"x_limit must be positive or None, got {x_limit}")
        self.cart_mass = float(cart_mass)
        self.pole_mass = float(pole_mass)
        self.pole_length = float(pole_length)
        self.friction = float(friction)
        self.gravity = float(gravity)
        self.max_force = float(max_force)
        self.x_limit = None if x_limit is None else float(x_limit)
        self.reward_width = float(reward_width)

    def dynamics(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        _, dx, dth, th = np.asarray(state, dtype=np.float64)
        u = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        big_m, m, ell, b, g = (
            self.cart_mass,
            self.pole_mass,
            self.pole_length,
            self.friction,
            self.gravity,
        )
        s, c = np.sin(th), np.cos(th)
        den = 4.0 * (big_m + m) - 3.0 * m * c * c
        ddx = (2.0 * m * ell * dth * dth * s + 3.0 * m * g * s * c + 4.0 * u - 4.0 * b * dx) / den
        ddth = -(
            3.0 * m * ell * dth * dth * s * c + 6.0 * (big_m + m) * g * s + 6.0 * (u - b * dx) * c
        ) / (ell * den)
        return np.array([dx, ddx, ddth, dth])

    def energy(self, state: ArrayLike) -> float:
        """Mechanical energy [J] (potential zero at the pivot height)."""
        _, dx, dth, th = np.asarray(state, dtype=np.float64)
        big_m, m, ell, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity
        kinetic = (
            0.5 * (big_m + m) * dx * dx
            + 0.5 * m * ell * dx * dth * np.cos(th)
            + m * ell * ell * dth * dth / 6.0
        )
        return float(kinetic - 0.5 * m * g * ell * np.cos(th))

    def tip_position(self, state: ArrayLike) -> FloatArray:
        """Pole tip ``(x, y)`` [m] relative to the track at pivot height."""
        x, _, _, th = np.asarray(state, dtype=np.float64)
        return np.array([x + self.pole_length * np.sin(th), -self.pole_length * np.cos(th)])

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        tip = self.tip_position(next_state)
        d2 = tip[0] ** 2 + (tip[1] - self.pole_length) ** 2
        return -saturating_cost(d2, self.reward_width)

    def constraint_values(self, state: ArrayLike) -> FloatArray | None:
        if self.x_limit is None:
            return None
        x = float(np.asarray(state, dtype=np.float64)[0])
        return np.array([x - self.x_limit, -self.x_limit - x])

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        ell = self.pole_length
        half = max(3.0 * ell, 1.2 * (self.x_limit or 0.0), abs(float(state[0])) + 2.0 * ell)
        canvas = Canvas(*canvas_size, x_range=(-half, half), y_center=0.0)
        canvas.line((-half, 0.0), (half, 0.0), (90, 90, 90), 2)
        if self.x_limit is not None:
            for xl in (-self.x_limit, self.x_limit):
                canvas.line((xl, -0.4 * ell), (xl, 0.4 * ell), (220, 40, 40), 3)
        x = float(state[0])
        canvas.circle((0.0, ell), 0.08 * ell, (40, 170, 40), outline=2)  # upright tip target
        canvas.rect(x - 0.3 * ell, -0.15 * ell, x + 0.3 * ell, 0.15 * ell, (60, 60, 160))
        tip = self.tip_position(state)
        canvas.line((x, 0.0), tip, (200, 130, 40), 6)
        canvas.circle(tip, 0.05 * ell, (120, 60, 20))
        canvas.circle((x, 0.0), 0.04 * ell, (0, 0, 0))
        return canvas
