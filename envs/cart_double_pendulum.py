"""Cart with a double pendulum, swing-up (``SafePilco/CartDoublePendulum-v0``)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ._common import Canvas, FloatArray, ODEEnv, saturating_cost

__all__ = ["CartDoublePendulumEnv"]


class CartDoublePendulumEnv(ODEEnv):
    """Cart-double-pendulum swing-up (the second cart benchmark of PILCO).

    A cart on a horizontal track carries a two-link pendulum: link 1 is hinged on the cart, link
    2 is hinged at the free end of link 1. Both links are **uniform rods** (link ``i`` has mass
    ``m_i``, length ``l_i``, centre of mass at ``l_i / 2`` and inertia ``m_i l_i^2 / 12`` about it);
    the hinges are frictionless, the cart has viscous friction ``b``. Both links start hanging
    down; the task is to swing them up and balance them upright.

    State (= observation order), SI units:
        ``x`` [m], ``x_dot`` [m/s], ``theta1_dot`` [rad/s], ``theta2_dot`` [rad/s],
        ``theta1`` [rad], ``theta2`` [rad]. Both angles are *absolute* (measured from the downward
        vertical, anticlockwise; ``0`` hanging down, ``pi`` upright); link 1's end is at
        ``(x + l1 sin theta1, -l1 cos theta1)``, the tip at that point plus
        ``(l2 sin theta2, -l2 cos theta2)``. Angles are not wrapped.

    Action: horizontal force on the cart ``u`` [N], ``|u| <= max_force`` (clipped).

    Equations of motion (derived from the Lagrangian, :meth:`dynamics`): with
    ``q = (x, theta1, theta2)``, ``a1 = (m1/2 + m2) l1``, ``a2 = m2 l2 / 2``,
    ``a12 = m2 l1 l2 / 2``, ``J1 = (m1/3 + m2) l1^2``, ``J2 = m2 l2^2 / 3``,
    ``s_i = sin theta_i``, ``c_i = cos theta_i``, ``s12 = sin(theta1 - theta2)``,
    ``c12 = cos(theta1 - theta2)``, the mass matrix and right-hand side of ``M(q) q_ddot = r`` are::

        M = [[M + m1 + m2, a1 c1,     a2 c2    ],
             [a1 c1,       J1,        a12 c12  ],
             [a2 c2,       a12 c12,   J2       ]]
        r = [u - b x_dot + a1 s1 theta1_dot^2 + a2 s2 theta2_dot^2,
             -a12 s12 theta2_dot^2 - g a1 s1,
              a12 s12 theta1_dot^2 - g a2 s2]

    The energy ``E = q_dot^T M q_dot / 2 - g (a1 c1 + a2 c2)`` (:meth:`energy`) obeys
    ``dE/dt = (u - b x_dot) x_dot``.

    Physical parameters (constructor arguments, defaults are PILCO's values):
        ``cart_mass`` M = 0.5 kg, ``link_masses`` (m1, m2) = (0.5, 0.5) kg, ``link_lengths``
        (l1, l2) = (0.6, 0.6) m, ``friction`` b = 0.1 N s/m on the cart, ``gravity``
        g = 9.82 m/s^2.

    Episode settings:
        ``dt`` = 0.05 s (zero-order hold, RK4 with ``n_substeps`` = 20), ``max_force`` = 20 N,
        horizon 100 steps (5 s), no termination. Initial state ``N(0, 0.1^2 I)`` (hanging down at
        rest, ``init_std`` = 0.1), measurement noise ``obs_noise_std`` = 0.01.

    Reward: ``-(1 - exp(-d^2 / (2 * 0.5^2)))`` with ``d`` the distance [m] of the tip of link 2
    from the upright target ``(0, l1 + l2)`` (``reward_width`` = 0.5 m).

    Example:
        >>> import numpy as np
        >>> env = CartDoublePendulumEnv()
        >>> state, info = env.reset(seed=0)
        >>> state.shape, state.dtype, env.action_space.shape
        ((6,), dtype('float64'), (1,))
        >>> state, reward, terminated, truncated, info = env.step(np.zeros(1))
        >>> state.shape, isinstance(reward, float), terminated, truncated
        ((6,), True, False, False)
        >>> bool(np.allclose(info["applied_action"], 0.0))
        True
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}
    state_names: ClassVar[tuple[str, ...]] = (
        "x",
        "x_dot",
        "theta1_dot",
        "theta2_dot",
        "theta1",
        "theta2",
    )

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        cart_mass: float = 0.5,
        link_masses: tuple[float, float] = (0.5, 0.5),
        link_lengths: tuple[float, float] = (0.6, 0.6),
        friction: float = 0.1,
        gravity: float = 9.82,
        dt: float = 0.05,
        max_force: float = 20.0,
        n_substeps: int = 20,
        init_mean: ArrayLike = 0.0,
        init_std: ArrayLike = 0.1,
        obs_noise_std: ArrayLike = 0.01,
        reward_width: float = 0.5,
    ) -> None:
        super().__init__(
            dt=dt,
            action_high=[max_force],
            init_mean=init_mean,
            init_std=init_std,
            obs_noise_std=obs_noise_std,
            render_mode=render_mode,
            n_substeps=n_substeps,
        )
        self.cart_mass = float(cart_mass)
        self.link_masses = (float(link_masses[0]), float(link_masses[1]))
        self.link_lengths = (float(link_lengths[0]), float(link_lengths[1]))
        self.friction = float(friction)
        self.gravity = float(gravity)
        self.max_force = float(max_force)
        self.reward_width = float(reward_width)

    def _coefficients(self) -> tuple[float, float, float, float, float]:
        m1, m2 = self.link_masses
        l1, l2 = self.link_lengths
        a1 = (0.5 * m1 + m2) * l1
        a2 = 0.5 * m2 * l2
        a12 = 0.5 * m2 * l1 * l2
        j1 = (m1 / 3.0 + m2) * l1 * l1
        j2 = m2 * l2 * l2 / 3.0
        return a1, a2, a12, j1, j2

    def mass_matrix(self, state: ArrayLike) -> FloatArray:
        """Generalised mass matrix ``M(q)`` for ``q = (x, theta1, theta2)``."""
        th1, th2 = np.asarray(state, dtype=np.float64)[4:6]
        a1, a2, a12, j1, j2 = self._coefficients()
        m_tot = self.cart_mass + sum(self.link_masses)
        c1, c2, c12 = np.cos(th1), np.cos(th2), np.cos(th1 - th2)
        return np.array(
            [
                [m_tot, a1 * c1, a2 * c2],
                [a1 * c1, j1, a12 * c12],
                [a2 * c2, a12 * c12, j2],
            ]
        )

    def dynamics(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        z = np.asarray(state, dtype=np.float64)
        _, dx, dth1, dth2, th1, th2 = z
        u = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        a1, a2, a12, _, _ = self._coefficients()
        g = self.gravity
        s1, s2, s12 = np.sin(th1), np.sin(th2), np.sin(th1 - th2)
        rhs = np.array(
            [
                u - self.friction * dx + a1 * s1 * dth1 * dth1 + a2 * s2 * dth2 * dth2,
                -a12 * s12 * dth2 * dth2 - g * a1 * s1,
                a12 * s12 * dth1 * dth1 - g * a2 * s2,
            ]
        )
        ddx, ddth1, ddth2 = np.linalg.solve(self.mass_matrix(z), rhs)
        return np.array([dx, ddx, ddth1, ddth2, dth1, dth2])

    def energy(self, state: ArrayLike) -> float:
        """Mechanical energy [J] (potential zero at the pivot height)."""
        z = np.asarray(state, dtype=np.float64)
        qd = z[1:4]
        a1, a2, _, _, _ = self._coefficients()
        kinetic = 0.5 * qd @ self.mass_matrix(z) @ qd
        return float(kinetic - self.gravity * (a1 * np.cos(z[4]) + a2 * np.cos(z[5])))

    def joint_positions(self, state: ArrayLike) -> FloatArray:
        """``(3, 2)`` array: pivot on the cart, end of link 1, tip of link 2 [m]."""
        x, _, _, _, th1, th2 = np.asarray(state, dtype=np.float64)
        l1, l2 = self.link_lengths
        p1 = np.array([x + l1 * np.sin(th1), -l1 * np.cos(th1)])
        p2 = p1 + np.array([l2 * np.sin(th2), -l2 * np.cos(th2)])
        return np.stack([np.array([x, 0.0]), p1, p2])

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        tip = self.joint_positions(next_state)[2]
        d2 = tip[0] ** 2 + (tip[1] - sum(self.link_lengths)) ** 2
        return -saturating_cost(d2, self.reward_width)

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        reach = sum(self.link_lengths)
        half = max(2.0 * reach, abs(float(state[0])) + 1.2 * reach)
        canvas = Canvas(*canvas_size, x_range=(-half, half), y_center=0.0)
        canvas.line((-half, 0.0), (half, 0.0), (90, 90, 90), 2)
        canvas.circle((0.0, reach), 0.05 * reach, (40, 170, 40), outline=2)
        x = float(state[0])
        canvas.rect(x - 0.15 * reach, -0.06 * reach, x + 0.15 * reach, 0.06 * reach, (60, 60, 160))
        joints = self.joint_positions(state)
        canvas.line(joints[0], joints[1], (200, 130, 40), 6)
        canvas.line(joints[1], joints[2], (180, 80, 30), 6)
        for p in joints:
            canvas.circle(p, 0.02 * reach, (0, 0, 0))
        return canvas
