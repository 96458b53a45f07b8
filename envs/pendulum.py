"""PILCO's single-pendulum swing-up (``SafePilco/PendulumSwingUp-v0``)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ._common import Canvas, FloatArray, ODEEnv, saturating_cost

__all__ = ["PendulumSwingUpEnv"]


class PendulumSwingUpEnv(ODEEnv):
    """Torque-driven pendulum swing-up with the dynamics of PILCO's pendulum benchmark.

    The pendulum is a **uniform rod** of mass ``m`` and length ``l`` pivoting about one end
    (inertia ``m l^2 / 3`` about the pivot), with viscous friction ``b`` at the pivot. A torque
    ``u`` acts at the pivot; the pendulum starts hanging down and is to be swung up and balanced.

    State (= observation order), SI units:
        ``theta_dot`` angular velocity [rad/s], ``theta`` angle [rad], ``0`` hanging down,
        ``pi`` upright; the tip is at ``(l sin(theta), -l cos(theta))``. Angles are not wrapped.

    Action: torque ``u`` [N m], ``|u| <= max_torque`` (clipped).

    Continuous-time dynamics (:meth:`dynamics`)::

        theta_ddot = (u - b theta_dot - m g l sin(theta) / 2) / (m l^2 / 3)

    The energy ``E = m l^2 theta_dot^2 / 6 - m g l cos(theta) / 2`` (:meth:`energy`) obeys
    ``dE/dt = (u - b theta_dot) theta_dot``.

    Physical parameters (constructor arguments, defaults are PILCO's):
        ``mass`` m = 1 kg, ``length`` l = 1 m, ``friction`` b = 0.01 N m s/rad,
        ``gravity`` g = 9.82 m/s^2.

    Episode settings:
        ``dt`` = 0.1 s (zero-order hold, RK4 with ``n_substeps`` = 10), ``max_torque`` = 2.5 N m,
        horizon 40 steps (4 s), no termination. Initial state ``N(0, 0.1^2 I)`` (hanging down at
        rest; ``init_std`` = 0.1), measurement noise ``obs_noise_std`` = 0.01.

    Reward: ``-(1 - exp(-d^2 / (2 * 0.5^2)))`` with ``d`` the distance [m] of the tip from the
    upright position ``(0, l)``: ``d^2 = l^2 sin^2(theta) + l^2 (1 + cos(theta))^2``
    (``reward_width`` = 0.5 m).

    Example:
        >>> import numpy as np
        >>> env = PendulumSwingUpEnv()
        >>> state, info = env.reset(seed=0)
        >>> state.shape, state.dtype, env.action_space.shape
        ((2,), dtype('float64'), (1,))
        >>> state, reward, terminated, truncated, info = env.step(np.zeros(1))
        >>> state.shape, isinstance(reward, float), terminated, truncated
        ((2,), True, False, False)
        >>> bool(np.allclose(info["applied_action"], 0.0))
        True
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    state_names: ClassVar[tuple[str, ...]] = ("theta_dot", "theta")
    render_size: ClassVar[tuple[int, int]] = (300, 300)

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        mass: float = 1.0,
        length: float = 1.0,
        friction: float = 0.01,
        gravity: float = 9.82,
        dt: float = 0.1,
        max_torque: float = 2.5,
        n_substeps: int = 10,
        init_mean: ArrayLike = 0.0,
        init_std: ArrayLike = 0.1,
        obs_noise_std: ArrayLike = 0.01,
        reward_width: float = 0.5,
    ) -> None:
        super().__init__(
            dt=dt,
            action_high=[max_torque],
            init_mean=init_mean,
            init_std=init_std,
            obs_noise_std=obs_noise_std,
            render_mode=render_mode,
            n_substeps=n_substeps,
        )
        self.mass = float(mass)
        self.length = float(length)
        self.friction = float(friction)
        self.gravity = float(gravity)
        self.max_torque = float(max_torque)
        self.reward_width = float(reward_width)

    def dynamics(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        dth, th = np.asarray(state, dtype=np.float64)
        u = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        m, ell = self.mass, self.length
        torque = u - self.friction * dth - 0.5 * m * self.gravity * ell * np.sin(th)
        ddth = torque / (m * ell * ell / 3.0)
        return np.array([ddth, dth])

    def energy(self, state: ArrayLike) -> float:
        """Mechanical energy [J] (potential zero at the pivot)."""
        dth, th = np.asarray(state, dtype=np.float64)
        m, ell = self.mass, self.length
        return float(m * ell * ell * dth * dth / 6.0 - 0.5 * m * self.gravity * ell * np.cos(th))

    def tip_position(self, state: ArrayLike) -> FloatArray:
        """Tip ``(x, y)`` [m] relative to the pivot."""
        th = float(np.asarray(state, dtype=np.float64)[1])
        return np.array([self.length * np.sin(th), -self.length * np.cos(th)])

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        tip = self.tip_position(next_state)
        d2 = tip[0] ** 2 + (tip[1] - self.length) ** 2
        return -saturating_cost(d2, self.reward_width)

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        ell = self.length
        canvas = Canvas(*canvas_size, x_range=(-1.3 * ell, 1.3 * ell), y_center=0.0)
        canvas.circle((0.0, ell), 0.06 * ell, (40, 170, 40), outline=2)
        tip = self.tip_position(state)
        canvas.line((0.0, 0.0), tip, (200, 130, 40), 8)
        canvas.circle((0.0, 0.0), 0.04 * ell, (0, 0, 0))
        u = float(self._last_action[0]) / self.max_torque  # torque indicator bar
        canvas.rect(0.0, -1.2 * ell, u * 1.2 * ell, -1.15 * ell, (200, 40, 40))
        return canvas
