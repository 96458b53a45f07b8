"""Tests of envs/unicycle.py (SafePilco/Unicycle-v0)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from _env_states import random_unicycle_state
from safe_pilco_envs import UnicycleEnv

ENV_ID = "SafePilco/Unicycle-v0"


# ---- an independent reference model --------------------------------------------------------
# Seven coordinates q = (x, y, theta, phi, psiw, psif, psit) with the rolling constraints
# x_dot = rw psiw_dot cos(phi), y_dot = rw psiw_dot sin(phi) enforced by Lagrange multipliers;
# kinetic energy from rotation matrices (exact product-rule derivatives) and positions, the
# Lagrangian derivatives by central differences. Nothing is shared with the environment's Kane
# formulation except the parameters.
_AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def _rot(axis: str, angle: float) -> np.ndarray:
    k = _skew(_AXES[axis])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def _chain(factors: list[tuple[str, int]], q: np.ndarray, qd: np.ndarray):
    """Rotation R = prod Rot(axis_i, q[idx_i]) and its exact time derivative."""
    mats = [_rot(ax, q[i]) for ax, i in factors]
    r = np.eye(3)
    for m in mats:
        r = r @ m
    rdot = np.zeros((3, 3))
    for k, (ax, i) in enumerate(factors):
        left = np.eye(3)
        for m in mats[:k]:
            left = left @ m
        right = np.eye(3)
        for m in mats[k + 1 :]:
            right = right @ m
        rdot += qd[i] * left @ mats[k] @ _skew(_AXES[ax]) @ right
    return r, rdot


def _vee(s: np.ndarray) -> np.ndarray:
    return np.array([s[2, 1], s[0, 2], s[1, 0]])


class _Reference:
    def __init__(self, env: UnicycleEnv) -> None:
        self.env = env
        cw, aw = env.wheel_inertia
        c_f, b_f, a_f = env.frame_inertia
        ct, at = env.turntable_inertia
        # (rotation chain, mass, body-frame inertia, distance of the centre of mass along z_f)
        lean = [("z", 3), ("x", 2)]
        self.bodies = [
            ([*lean, ("y", 4)], env.wheel_mass, np.diag([aw, cw, aw]), None),
            ([*lean, ("y", 5)], env.frame_mass, np.diag([b_f, c_f, a_f]), env.frame_com_height),
            (
                [*lean, ("y", 5), ("z", 6)],
                env.turntable_mass,
                np.diag([at, at, ct]),
                env.turntable_height,
            ),
        ]

    def kinematics(self, q: np.ndarray, qd: np.ndarray):
        rw = self.env.wheel_radius
        r_l, rd_l = _chain([("z", 3), ("x", 2)], q, qd)
        r_f, rd_f = _chain([("z", 3), ("x", 2), ("y", 5)], q, qd)
        contact, contact_dot = np.array([q[0], q[1], 0.0]), np.array([qd[0], qd[1], 0.0])
        centre = contact + rw * r_l[:, 2]
        centre_dot = contact_dot + rw * rd_l[:, 2]
        out = []
        for chain, mass, inertia, dist in self.bodies:
            r, rd = _chain(chain, q, qd)
            if dist is None:
                p, v = centre, centre_dot
            else:
                p, v = centre + dist * r_f[:, 2], centre_dot + dist * rd_f[:, 2]
            out.append((mass, inertia, r, rd, p, v))
        return out, contact, centre

    def kinetic(self, q: np.ndarray, qd: np.ndarray) -> float:
        total = 0.0
        for mass, inertia, r, rd, _, v in self.kinematics(q, qd)[0]:
            w_body = _vee(r.T @ rd)
            total += 0.5 * mass * v @ v + 0.5 * w_body @ inertia @ w_body
        return total

    def potential(self, q: np.ndarray) -> float:
        bodies = self.kinematics(q, np.zeros(7))[0]
        return self.env.gravity * sum(mass * p[2] for mass, _, _, _, p, _ in bodies)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        eye = np.eye(7)
        t = [self.kinetic(q, eye[i]) for i in range(7)]
        m = np.empty((7, 7))
        for i in range(7):
            for j in range(7):
                m[i, j] = 2 * t[i] if i == j else self.kinetic(q, eye[i] + eye[j]) - t[i] - t[j]
        return m

    def accelerations(self, q: np.ndarray, qd: np.ndarray, torques: np.ndarray) -> np.ndarray:
        h = 1e-6
        eye = np.eye(7)
        m = self.mass_matrix(q)
        mdot_qd = (self.mass_matrix(q + h * qd) - self.mass_matrix(q - h * qd)) @ qd / (2 * h)
        dt_dq = np.array(
            [(self.kinetic(q + h * e, qd) - self.kinetic(q - h * e, qd)) / (2 * h) for e in eye]
        )
        dv_dq = np.array(
            [(self.potential(q + h * e) - self.potential(q - h * e)) / (2 * h) for e in eye]
        )
        v_t, u_w = torques
        gen_force = np.array([0, 0, 0, 0, u_w, -u_w, v_t])
        rw, phi = self.env.wheel_radius, q[3]
        a = np.array([[1, 0, 0, 0, -rw * np.cos(phi), 0, 0], [0, 1, 0, 0, -rw * np.sin(phi), 0, 0]])
        adot_qd = np.array([rw * np.sin(phi) * qd[3] * qd[4], -rw * np.cos(phi) * qd[3] * qd[4]])
        kkt = np.block([[m, a.T], [a, np.zeros((2, 2))]])
        rhs = np.concatenate([gen_force - dv_dq - (mdot_qd - dt_dq), -adot_qd])
        return np.linalg.solve(kkt, rhs)[:7]


def _to_reference(z: np.ndarray, rw: float) -> tuple[np.ndarray, np.ndarray]:
    """Env state -> (q, q_dot) of the reference model."""
    q = np.array([z[5], z[6], z[7], z[8], z[9], z[10], z[11]])
    qd = np.array([rw * z[2] * np.cos(z[8]), rw * z[2] * np.sin(z[8]), *z[0:5]])
    return q, qd


def test_rolling_constraint_means_no_slip_at_the_contact() -> None:
    # the wheel's material point at the contact has zero velocity: v_centre + w x (P - C) = 0
    env = UnicycleEnv()
    ref = _Reference(env)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, qd = _to_reference(random_unicycle_state(rng), env.wheel_radius)
        bodies, contact, centre = ref.kinematics(q, qd)
        _, _, r_w, rd_w, _, v_w = bodies[0]
        omega = _vee(rd_w @ r_w.T)
        np.testing.assert_allclose(v_w + np.cross(omega, contact - centre), 0.0, atol=1e-12)


def test_dynamics_match_the_constrained_lagrangian_reference() -> None:
    env = UnicycleEnv()
    ref = _Reference(env)
    rng = np.random.default_rng(5)
    for _ in range(4):
        z = random_unicycle_state(rng)
        torques = rng.uniform(-1.0, 1.0, size=2) * [10.0, 50.0]
        dz = env.dynamics(z, torques)
        q, qd = _to_reference(z, env.wheel_radius)
        qdd = ref.accelerations(q, qd, torques)
        np.testing.assert_allclose(dz[:5], qdd[2:], rtol=1e-5, atol=1e-5 * np.abs(qdd).max())
        np.testing.assert_allclose(dz[5:], qd, atol=1e-14)  # kinematic part
        assert env.energy(z) == pytest.approx(ref.kinetic(q, qd) + ref.potential(q), rel=1e-12)


# ---- closed-form special cases -------------------------------------------------------------
def test_planar_pitch_motion_is_the_wheeled_inverted_pendulum() -> None:
    env = UnicycleEnv()
    mw, mf, mt = env.wheel_mass, env.frame_mass, env.turntable_mass
    rw, lf, lt, g = env.wheel_radius, env.frame_com_height, env.turntable_height, env.gravity
    a = (mw + mf + mt) * rw**2 + env.wheel_inertia[0]
    b = (mf * lf + mt * lt) * rw
    c = mf * lf**2 + mt * lt**2 + env.frame_inertia[0] + env.turntable_inertia[1]
    for psi, dpw, dpf, u_w in [(0.3, 1.0, -0.5, 5.0), (-1.0, -2.0, 2.0, -20.0)]:
        z = np.zeros(12)
        z[2], z[3], z[10], z[8] = dpw, dpf, psi, 0.7
        dz = env.dynamics(z, [0.0, u_w])
        mass = np.array([[a, b * np.cos(psi)], [b * np.cos(psi), c]])
        rhs = np.array([u_w + b * np.sin(psi) * dpf**2, -u_w + g * (b / rw) * np.sin(psi)])
        np.testing.assert_allclose(dz[2:4], np.linalg.solve(mass, rhs), rtol=1e-12)
        np.testing.assert_allclose(dz[[0, 1, 4]], 0.0, atol=1e-12)  # stays in the plane


def test_sideways_fall_from_rest() -> None:
    env = UnicycleEnv()
    heights = np.array([0.0, env.frame_com_height, env.turntable_height]) + env.wheel_radius
    masses = np.array([env.wheel_mass, env.frame_mass, env.turntable_mass])
    inertia = (
        np.sum(masses * heights**2)
        + env.wheel_inertia[1]
        + env.frame_inertia[1]
        + env.turntable_inertia[1]
    )  # about the forward axis through the contact point
    z = np.zeros(12)
    z[7] = 0.3
    dz = env.dynamics(z, [0.0, 0.0])
    assert dz[0] == pytest.approx(env.gravity * np.sum(masses * heights) * np.sin(0.3) / inertia)
    np.testing.assert_allclose(dz[1:5], 0.0, atol=1e-12)


def test_turntable_torque_yaws_the_upright_unicycle() -> None:
    env = UnicycleEnv()
    torque = 3.0
    dz = env.dynamics(np.zeros(12), [torque, 0.0])
    yaw_inertia = env.wheel_inertia[1] + env.frame_inertia[2]  # wheel diameter + frame long axis
    assert dz[1] == pytest.approx(-torque / yaw_inertia)
    assert dz[4] == pytest.approx(torque / env.turntable_inertia[0] + torque / yaw_inertia)
    np.testing.assert_allclose(dz[[0, 2, 3]], 0.0, atol=1e-12)


# ---- falling -------------------------------------------------------------------------------
def test_falling_terminates_and_freezes_the_state() -> None:
    env = gym.make(ENV_ID, obs_noise_std=0.0)
    start = np.zeros(12)
    start[7] = 0.3  # leaning sideways, uncontrolled
    env.reset(seed=0, options={"state": start})
    for _ in range(67):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2))
        if terminated:
            break
    assert terminated and not truncated and info["fallen"]
    assert reward == -1.0
    # integration stopped at the first sub-step past the fall angle
    assert np.pi / 2 <= abs(obs[7]) < np.pi / 2 + 0.1
    assert np.all(np.isfinite(obs))


def test_without_termination_a_fall_is_absorbing_with_maximal_cost() -> None:
    env = UnicycleEnv(terminate_on_fall=False, obs_noise_std=0.0)
    start = np.zeros(12)
    start[10] = 0.5  # pitched forward
    env.reset(seed=0, options={"state": start})
    rewards, states = [], []
    for _ in range(30):
        obs, reward, terminated, _, info = env.step(np.zeros(2))
        assert not terminated
        rewards.append(reward)
        states.append(obs)
    assert info["fallen"]
    assert rewards[-1] == -1.0
    np.testing.assert_array_equal(states[-1], states[-2])


def test_upright_start_reward_near_zero() -> None:
    env = UnicycleEnv()
    z = np.zeros(12)
    assert env.reward(z, np.zeros(2), z) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(env.turntable_position(z), [0, 0, 0.225 + 0.81], atol=1e-12)
