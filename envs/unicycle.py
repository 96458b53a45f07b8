"""PILCO's robotic unicycle: balance a wheel-frame-turntable robot (``SafePilco/Unicycle-v0``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ._common import Canvas, FloatArray, ODEEnv, rk4_zoh, saturating_cost

__all__ = ["UnicycleEnv"]

_EZ = np.array([0.0, 0.0, 1.0])


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product of two 3-vectors (much faster than ``np.cross`` for single vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _skew(r: FloatArray) -> FloatArray:
    """Matrix ``S(r)`` with ``S(r) @ w = r x w``."""
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


@dataclass(frozen=True)
class _Body:
    """Kinematic quantities of one rigid body at a given state (world coordinates)."""

    mass: float
    inertia: FloatArray  # (3, 3) inertia tensor about the centre of mass
    V: FloatArray  # (3, 5) partial velocities of the centre of mass
    W: FloatArray  # (3, 5) partial angular velocities
    accel0: FloatArray  # (3,) acceleration of the centre of mass for zero generalised accelerations
    alpha0: FloatArray  # (3,) angular acceleration for zero generalised accelerations
    height: float  # height of the centre of mass above the ground [m]


class UnicycleEnv(ODEEnv):
    """The robotic unicycle of the PILCO papers (Deisenroth's thesis; McHutchon; Forster).

    **Full 3-D rigid-body model, rolling without slipping** (not a planar reduction). The robot
    has three bodies:

    * a *wheel* (a thin disc of radius ``rw``) rolling on a horizontal plane without slipping or
      lifting off, contact at a single point;
    * a *frame* hinged on the wheel axle (a wheel motor applies the torque ``U`` between frame
      and wheel about the axle);
    * a *turntable* (flywheel) on top of the frame, rotating about the frame's long axis; a motor
      applies the torque ``V`` between frame and turntable about that axis. Spinning the turntable
      yaws the frame, which together with the wheel steers the unicycle under its roll.

    Geometry and angles (world frame: ``X``, ``Y`` horizontal, ``Z`` up):

    * ``phi`` (yaw): heading of the wheel, the wheel's forward direction is
      ``x_L = (cos phi, sin phi, 0)``;
    * ``theta`` (roll, "tilt"): rotation of the wheel plane about ``x_L``; the wheel plane
      contains ``x_L`` and ``z_L = (sin phi sin theta, -cos phi sin theta, cos theta)``, the axle is
      ``y_L = z_L x x_L``; the wheel centre is at ``contact + rw z_L``;
    * ``psiw``: rotation of the wheel about the axle, relative to the ``(x_L, y_L, z_L)`` frame;
    * ``psif`` (pitch of the frame, "fork"): rotation of the frame about the axle relative to
      ``z_L``; the frame's long axis is ``z_f = sin(psif) x_L + cos(psif) z_L``;
    * ``psit``: rotation of the turntable about ``z_f`` relative to the frame;
    * ``x``, ``y``: position of the wheel's contact point on the ground. Rolling gives
      ``dx/dt = rw psiw_dot cos(phi)``, ``dy/dt = rw psiw_dot sin(phi)``.

    The centre of mass of the frame is at ``wheel centre + rf z_f``, the turntable's at
    ``wheel centre + r z_f``. The equations of motion are Kane's equations in the five generalised
    speeds ``(theta_dot, phi_dot, psiw_dot, psif_dot, psit_dot)``: the mass matrix and forcing are
    assembled numerically from analytic partial velocities, partial angular velocities and
    velocity-product accelerations of the three bodies (see :meth:`dynamics`); the rolling contact
    forces do no work and drop out. With no friction, the energy (:meth:`energy`) satisfies
    ``dE/dt = U (psiw_dot - psif_dot) + V psit_dot``.

    State (= observation order, PILCO's): ``theta_dot, phi_dot, psiw_dot, psif_dot, psit_dot``
    [rad/s], ``x, y`` [m], ``theta, phi, psiw, psif, psit`` [rad]. Angles are not wrapped.

    Action: ``(V, U)`` = (turntable torque, wheel torque) [N m], ``|V| <= 10``, ``|U| <= 50``
    (PILCO's limits; clipped).

    Physical parameters (constructor arguments; defaults are the values of PILCO's unicycle
    model): masses ``wheel_mass`` mw = 1 kg, ``frame_mass`` mf = 23.5 kg, ``turntable_mass``
    mt = 10 kg; ``wheel_radius`` rw = 0.225 m; ``frame_com_height`` rf = 0.54 m (axle to the
    frame's centre of mass); ``turntable_height`` r = 0.81 m (axle to the turntable's centre);
    wheel inertia 0.0484 kg m^2 about the axle and 0.0242 kg m^2 about a diameter; frame
    principal inertias about its centre of mass 0.8292 (axle axis), 0.4608 (forward axis
    ``x_f``), 0.4248 (long axis ``z_f``) kg m^2; turntable inertia 0.2 kg m^2 about its spin
    axis and 1.3 kg m^2 about a diameter; ``gravity`` g = 9.82 m/s^2; no friction.
    (PILCO lists the frame inertias as ``Cf``, ``Bf``, ``Af``; the axis assignment above is how
    this module reads them.)

    Episode settings: ``dt`` = 0.15 s (zero-order hold, RK4 with ``n_substeps`` = 15), horizon
    67 steps (10 s). Initial state ``N(0, diag(init_std^2))`` with standard deviations 0.02 for
    the rates and angles and 0.1 m for ``x``, ``y``; measurement noise std 0.01 on the rates and
    0.003 on positions and angles (PILCO's scenario values).

    Falling: the unicycle has fallen once ``|theta|`` or ``|psif|`` reaches ``fall_angle``
    (default ``pi / 2``, PILCO's criterion; ``info["fallen"]``). The model does not represent the
    frame hitting the ground, and its coordinates are singular at ``|theta| = pi / 2`` (the yaw
    axis lines up with the axle), so a fall is **absorbing**: integration stops at the first RK4
    sub-step at which the fall angle is reached and a fallen state never changes again. By
    default the episode then **terminates** (``terminated=True``); with
    ``terminate_on_fall=False`` it keeps running in the frozen state with the maximum cost
    (reward -1 per step), which suits fixed-horizon PILCO roll-outs.

    Reward: ``-(1 - exp(-d^2 / (2 * 1.0^2)))`` where ``d`` [m] is the distance of the turntable's
    centre from the point ``rw + r`` straight above the contact point (where it is when wheel and
    frame are upright); ``reward_width`` = 1 m as PILCO's unicycle cost width. A fallen state
    gets -1.

    Example:
        >>> import numpy as np
        >>> env = UnicycleEnv()
        >>> state, info = env.reset(seed=0)
        >>> state.shape, state.dtype, env.action_space.shape
        ((12,), dtype('float64'), (2,))
        >>> state, reward, terminated, truncated, info = env.step(np.zeros(2))
        >>> state.shape, isinstance(reward, float), terminated, truncated
        ((12,), True, False, False)
        >>> bool(np.allclose(info["applied_action"], 0.0))
        True
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 7}
    state_names: ClassVar[tuple[str, ...]] = (
        "theta_dot",
        "phi_dot",
        "psiw_dot",
        "psif_dot",
        "psit_dot",
        "x",
        "y",
        "theta",
        "phi",
        "psiw",
        "psif",
        "psit",
    )
    render_size: ClassVar[tuple[int, int]] = (600, 300)

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        wheel_mass: float = 1.0,
        frame_mass: float = 23.5,
        turntable_mass: float = 10.0,
        wheel_radius: float = 0.225,
        frame_com_height: float = 0.54,
        turntable_height: float = 0.81,
        wheel_inertia: tuple[float, float] = (0.0484, 0.0242),
        frame_inertia: tuple[float, float, float] = (0.8292, 0.4608, 0.4248),
        turntable_inertia: tuple[float, float] = (0.2, 1.3),
        gravity: float = 9.82,
        dt: float = 0.15,
        max_torques: tuple[float, float] = (10.0, 50.0),
        n_substeps: int = 15,
        init_mean: ArrayLike = 0.0,
        init_std: ArrayLike = (0.02,) * 5 + (0.1, 0.1) + (0.02,) * 5,
        obs_noise_std: ArrayLike = (0.01,) * 5 + (0.003,) * 7,
        fall_angle: float = np.pi / 2,
        terminate_on_fall: bool = True,
        reward_width: float = 1.0,
    ) -> None:
        super().__init__(
            dt=dt,
            action_high=max_torques,
            init_mean=init_mean,
            init_std=init_std,
            obs_noise_std=obs_noise_std,
            render_mode=render_mode,
            n_substeps=n_substeps,
        )
        if self.action_space.shape != (2,):
            raise ValueError("max_torques must have two entries (turntable, wheel)")
        self.wheel_mass = float(wheel_mass)
        self.frame_mass = float(frame_mass)
        self.turntable_mass = float(turntable_mass)
        self.wheel_radius = float(wheel_radius)
        self.frame_com_height = float(frame_com_height)
        self.turntable_height = float(turntable_height)
        #: (about the axle, about a diameter) [kg m^2]
        self.wheel_inertia = (float(wheel_inertia[0]), float(wheel_inertia[1]))
        #: (axle axis, forward axis x_f, long axis z_f) about the frame's centre of mass [kg m^2]
        self.frame_inertia = tuple(float(v) for v in frame_inertia)
        #: (about the spin axis z_f, about a diameter) [kg m^2]
        self.turntable_inertia = (float(turntable_inertia[0]), float(turntable_inertia[1]))
        self.gravity = float(gravity)
        self.max_torques = (float(max_torques[0]), float(max_torques[1]))
        self.fall_angle = float(fall_angle)
        self.terminate_on_fall = bool(terminate_on_fall)
        self.reward_width = float(reward_width)

    # ---- kinematics ------------------------------------------------------------------------
    @staticmethod
    def _axes(theta: float, phi: float, psif: float) -> tuple[FloatArray, ...]:
        """Unit vectors ``x_L, y_L, z_L`` (lean frame) and ``x_f, z_f`` (frame)."""
        sp, cp, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
        x_l = np.array([cp, sp, 0.0])
        y_l = np.array([-sp * ct, cp * ct, st])
        z_l = np.array([sp * st, -cp * st, ct])
        sf, cf = np.sin(psif), np.cos(psif)
        x_f = cf * x_l - sf * z_l
        z_f = sf * x_l + cf * z_l
        return x_l, y_l, z_l, x_f, z_f

    def _bodies(self, state: FloatArray) -> tuple[_Body, _Body, _Body]:
        """Wheel, frame and turntable kinematics at ``state``."""
        u = state[:5]
        dth, dph, dpw, dpf, dpt = u
        x_l, y_l, z_l, x_f, z_f = self._axes(state[7], state[8], state[10])
        rw = self.wheel_radius
        zero = np.zeros(3)
        # partial angular velocities, columns ordered as the generalised speeds u
        w_wheel = np.column_stack([x_l, _EZ, y_l, zero, zero])
        w_frame = np.column_stack([x_l, _EZ, zero, y_l, zero])
        w_turn = np.column_stack([x_l, _EZ, zero, y_l, z_f])
        om_lean = dph * _EZ + dth * x_l
        om_wheel = w_wheel @ u
        om_frame = w_frame @ u
        # angular accelerations at zero generalised accelerations (rates of the moving axes)
        alpha_lean = dth * _cross(om_lean, x_l)
        alpha_wheel = alpha_lean + dpw * _cross(om_lean, y_l)
        alpha_frame = alpha_lean + dpf * _cross(om_lean, y_l)
        alpha_turn = alpha_frame + dpt * _cross(om_frame, z_f)
        # wheel centre: v = omega_wheel x (rw z_L) because the wheel's contact point is at rest;
        # column-wise, W_col x r = -S(r) W_col
        v_centre = -rw * _skew(z_l) @ w_wheel
        a_centre = rw * (_cross(alpha_wheel, z_l) + _cross(om_wheel, _cross(om_lean, z_l)))
        h_centre = rw * z_l[2]

        def on_frame_axis(dist: float) -> tuple[FloatArray, FloatArray, float]:
            r = dist * z_f
            v = v_centre - _skew(r) @ w_frame
            a = a_centre + _cross(alpha_frame, r) + _cross(om_frame, _cross(om_frame, r))
            return v, a, h_centre + r[2]

        c_w, a_w = self.wheel_inertia
        i_wheel = a_w * np.eye(3) + (c_w - a_w) * np.outer(y_l, y_l)
        c_f, b_f, a_f = self.frame_inertia
        i_frame = c_f * np.outer(y_l, y_l) + b_f * np.outer(x_f, x_f) + a_f * np.outer(z_f, z_f)
        c_t, a_t = self.turntable_inertia
        i_turn = a_t * np.eye(3) + (c_t - a_t) * np.outer(z_f, z_f)

        v_f, a_f0, h_f = on_frame_axis(self.frame_com_height)
        v_t, a_t0, h_t = on_frame_axis(self.turntable_height)
        return (
            _Body(self.wheel_mass, i_wheel, v_centre, w_wheel, a_centre, alpha_wheel, h_centre),
            _Body(self.frame_mass, i_frame, v_f, w_frame, a_f0, alpha_frame, h_f),
            _Body(self.turntable_mass, i_turn, v_t, w_turn, a_t0, alpha_turn, h_t),
        )

    # ---- model interface -------------------------------------------------------------------
    def dynamics(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        """Kane's equations ``M(q) du/dt = f(q, u, torques)`` plus the rolling kinematics.

        ``M = sum_b m_b V_b^T V_b + W_b^T I_b W_b`` and
        ``f = sum_b V_b^T (-m_b g e_Z - m_b a_b0) + W_b^T (-I_b alpha_b0 - w_b x I_b w_b) + Q``
        with generalised motor forces ``Q = (0, 0, U, -U, V)``.
        """
        z = np.asarray(state, dtype=np.float64)
        torque_t, torque_w = np.asarray(action, dtype=np.float64).reshape(2)
        u = z[:5]
        mass = np.zeros((5, 5))
        force = np.array([0.0, 0.0, torque_w, -torque_w, torque_t])
        for body in self._bodies(z):
            om = body.W @ u
            mass += body.mass * body.V.T @ body.V + body.W.T @ body.inertia @ body.W
            force += body.V.T @ (-body.mass * (self.gravity * _EZ + body.accel0))
            force -= body.W.T @ (body.inertia @ body.alpha0 + _cross(om, body.inertia @ om))
        du = np.linalg.solve(mass, force)
        rw, phi = self.wheel_radius, z[8]
        return np.concatenate([du, [rw * u[2] * np.cos(phi), rw * u[2] * np.sin(phi)], u])

    def transition(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        """RK4 zero-order-hold step of :meth:`dynamics`, frozen at a fall (see the class doc)."""
        z = np.array(state, dtype=np.float64)
        if self.is_fallen(z):
            return z
        u = np.asarray(action, dtype=np.float64).reshape(2)
        return rk4_zoh(self.dynamics, z, u, self.dt, self.n_substeps, stop=self.is_fallen)

    def energy(self, state: ArrayLike) -> float:
        """Kinetic plus gravitational potential energy [J] (potential zero at ground level)."""
        z = np.asarray(state, dtype=np.float64)
        u = z[:5]
        total = 0.0
        for body in self._bodies(z):
            v, om = body.V @ u, body.W @ u
            total += 0.5 * body.mass * v @ v + 0.5 * om @ body.inertia @ om
            total += body.mass * self.gravity * body.height
        return float(total)

    def turntable_position(self, state: ArrayLike) -> FloatArray:
        """World position [m] of the turntable's centre."""
        z = np.asarray(state, dtype=np.float64)
        _, _, z_l, _, z_f = self._axes(z[7], z[8], z[10])
        contact = np.array([z[5], z[6], 0.0])
        return contact + self.wheel_radius * z_l + self.turntable_height * z_f

    def is_fallen(self, state: ArrayLike) -> bool:
        """``|theta| >= fall_angle`` or ``|psif| >= fall_angle``."""
        z = np.asarray(state, dtype=np.float64)
        return bool(abs(z[7]) >= self.fall_angle or abs(z[10]) >= self.fall_angle)

    def is_terminal(self, state: FloatArray) -> bool:
        return self.terminate_on_fall and self.is_fallen(state)

    def extra_info(self, state: FloatArray) -> dict[str, Any]:
        return {"fallen": self.is_fallen(state)}

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        if self.is_fallen(next_state):
            return -1.0
        top = self.turntable_position(next_state)
        upright = np.array(
            [next_state[5], next_state[6], self.wheel_radius + self.turntable_height]
        )
        return -saturating_cost(float(np.sum((top - upright) ** 2)), self.reward_width)

    # ---- rendering -------------------------------------------------------------------------
    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        """Side view (left, looking along the axle) and rear view (right, looking forward)."""
        rw, height = self.wheel_radius, self.turntable_height
        half_w = 1.05 * (rw + height)
        canvas = Canvas(
            *canvas_size, x_range=(-2.0 * half_w, 2.0 * half_w), y_center=0.45 * (rw + height)
        )
        x_l, y_l, z_l, x_f, z_f = self._axes(state[7], state[8], state[10])
        heading = np.array([np.cos(state[8]), np.sin(state[8]), 0.0])
        lateral = np.array([-heading[1], heading[0], 0.0])
        centre = rw * z_l  # relative to the contact point
        top = centre + height * z_f
        ang = np.linspace(0.0, 2.0 * np.pi, 33)
        rim = centre + rw * (np.cos(ang)[:, None] * x_l + np.sin(ang)[:, None] * z_l)
        disc_r = 0.6 * rw
        disc = top + disc_r * (np.cos(ang)[:, None] * x_f + np.sin(ang)[:, None] * y_l)
        for offset, axis in ((-half_w, heading), (half_w, lateral)):

            def proj(p: FloatArray, offset: float = offset, axis: FloatArray = axis) -> FloatArray:
                p = np.atleast_2d(p)
                return np.column_stack([offset + p @ axis, p[:, 2]])

            canvas.line((offset - 0.9 * half_w, 0.0), (offset + 0.9 * half_w, 0.0), (90, 90, 90), 2)
            canvas.line((offset, 0.0), (offset, rw + height), (200, 220, 200), 1)
            canvas.polyline(proj(rim), (40, 40, 40), 3)
            canvas.line(proj(centre)[0], proj(top)[0], (60, 60, 160), 6)
            canvas.polyline(proj(disc), (200, 130, 40), 4)
        return canvas
