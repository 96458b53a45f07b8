"""What every registered environment must satisfy, over the table :data:`ENVS` (one row each).

Per environment: gymnasium's ``check_env`` (raw, registered, the unwrapped env, and the variants of
its row), its spaces and published parameters, reproducible seeding, headless ``rgb_array``
rendering and action clipping. Physics checks of the same shape over the ODE environments:
the power balance ``dE/dt = P`` of the dynamics (:data:`POWER`) and energy conservation without
friction and input, with fourth-order convergence of the drift (:data:`ENERGY`). What only one
environment has is in its own module, ``test_env_<name>.py``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from _env_states import random_unicycle_state
from safe_pilco_envs import (
    CartDoublePendulumEnv,
    CartPoleSwingUpEnv,
    LinearCarsEnv,
    ObstacleNavigationEnv,
    PendulumSwingUpEnv,
    UnicycleEnv,
)

_NO_MUJOCO = pytest.mark.skipif(
    importlib.util.find_spec("mujoco") is None,
    reason="the swimmer needs the optional extra [mujoco]",
)


@dataclass(frozen=True)
class EnvCase:
    """One registered environment and what its defaults must be."""

    env_id: str
    action_high: tuple[float, ...]
    obs_dim: int
    #: the control period (None: the environment has none)
    dt: float | None
    #: attribute -> published default value (arrays compared elementwise, the rest with ==)
    parameters: dict[str, Any] = field(default_factory=dict)
    #: the class, for an environment of this package (checked raw too, rendered by its canvas);
    #: None for a wrapper of gymnasium's environment, whose own renderer is not checked here
    cls: type[gym.Env[Any, Any]] | None = None
    #: keyword arguments of further instances checked with check_env
    variants: tuple[dict[str, Any], ...] = ()
    #: keyword arguments for the seeding check (a start with noise, so that seeds differ)
    seeding: dict[str, Any] = field(default_factory=dict)
    #: keyword arguments of the rendered instance; None: no headless rendering (MuJoCo needs GL)
    render: dict[str, Any] | None = field(default_factory=dict)
    action_dtype: type = np.float64
    #: whether out-of-box actions are clipped and reported in info["applied_action"]
    clips: bool = True
    #: whether it needs the optional extra [mujoco]
    mujoco: bool = False


ENVS = [
    EnvCase(
        "SafePilco/CartPoleSwingUp-v0",
        (10.0,),
        4,
        0.1,
        {
            "cart_mass": 0.5,
            "pole_mass": 0.5,
            "pole_length": 0.5,
            "friction": 0.1,
            "gravity": 9.82,
            "obs_noise_std": np.asarray(0.01),
        },
        cls=CartPoleSwingUpEnv,
        variants=({"x_limit": 1.0},),
        render={"x_limit": 1.0},  # the track limits drawn too
    ),
    EnvCase(
        "SafePilco/CartDoublePendulum-v0",
        (20.0,),
        6,
        0.05,
        {
            "cart_mass": 0.5,
            "link_masses": (0.5, 0.5),
            "link_lengths": (0.6, 0.6),
            "friction": 0.1,
            "gravity": 9.82,
        },
        cls=CartDoublePendulumEnv,
    ),
    EnvCase(
        "SafePilco/PendulumSwingUp-v0",
        (2.5,),
        2,
        0.1,
        {"mass": 1.0, "length": 1.0, "friction": 0.01, "gravity": 9.82},
        cls=PendulumSwingUpEnv,
    ),
    EnvCase(
        "SafePilco/Unicycle-v0",
        (10.0, 50.0),
        12,
        0.15,
        {
            "wheel_mass": 1.0,
            "frame_mass": 23.5,
            "turntable_mass": 10.0,
            "wheel_radius": 0.225,
            "frame_com_height": 0.54,
            "turntable_height": 0.81,
        },
        cls=UnicycleEnv,
    ),
    EnvCase(
        "SafePilco/LinearCars-v0",
        (0.4,),
        4,
        0.5,
        {"mass": 1.0, "friction": 0.001},
        cls=LinearCarsEnv,
    ),
    EnvCase(
        "SafePilco/ObstacleNavigation-v0",
        (1.0, 1.0),
        4,
        0.2,
        {"obstacles": np.array([[2.0, 2.0, 0.8]]), "goal": np.array([4.0, 4.0])},
        cls=ObstacleNavigationEnv,
    ),
    EnvCase(
        "SafePilco/MountainCarFixedStart-v0",
        (1.0,),
        2,
        None,
        variants=({"init_std": (0.1, 0.01)},),
        seeding={"init_std": (0.05, 0.01)},
        action_dtype=np.float32,
        clips=False,
    ),
    EnvCase(
        "SafePilco/PendulumFixedStart-v0",
        (2.0,),
        2,
        0.05,
        variants=({"init_std": (0.1, 0.01)}, {"observation": "trig"}),
        seeding={"init_std": (0.05, 0.01)},
        action_dtype=np.float32,
        clips=False,
    ),
    EnvCase(
        "SafePilco/SafeSwimmer-v0",
        (1.0, 1.0),
        9,
        0.04,
        render=None,
        action_dtype=np.float32,
        mujoco=True,
    ),
]


def _params(cases: list[EnvCase]) -> list[Any]:
    return [
        pytest.param(c, id=c.env_id.split("/")[1], marks=[_NO_MUJOCO] if c.mujoco else [])
        for c in cases
    ]


def _variant_params(cases: list[EnvCase]) -> list[Any]:
    """(case, kwargs): the default instance and each variant of each case."""
    out = []
    for p in _params(cases):
        (case,) = p.values
        for i, kwargs in enumerate([{}, *case.variants]):
            out.append(pytest.param(case, kwargs, id=f"{p.id}-{i}", marks=p.marks))
    return out


OWN = [c for c in ENVS if c.cls is not None]


# ---- gymnasium's API checks ----------------------------------------------------------------
@pytest.mark.parametrize(("case", "kwargs"), _variant_params(OWN))
def test_check_env_raw(strict_check_env, case: EnvCase, kwargs: dict[str, Any]) -> None:
    assert case.cls is not None
    strict_check_env(case.cls(**kwargs))


@pytest.mark.parametrize(("case", "kwargs"), _variant_params(ENVS))
def test_check_env_registered(strict_check_env, case: EnvCase, kwargs: dict[str, Any]) -> None:
    # includes the numpy rgb_array render check where the environment renders headless
    strict_check_env(gym.make(case.env_id, **kwargs), skip_render_check=case.render is None)


@pytest.mark.parametrize("case", _params(ENVS))
def test_check_env_unwrapped(strict_check_env, case: EnvCase) -> None:
    # gymnasium's own renderers (of the wrapped environments) need pygame or OpenGL, which this
    # project does not depend on
    strict_check_env(gym.make(case.env_id).unwrapped, skip_render_check=case.cls is None)


@pytest.mark.parametrize("case", _params(ENVS))
def test_spaces_and_published_parameters(case: EnvCase) -> None:
    env = gym.make(case.env_id)
    assert env.action_space.dtype == case.action_dtype
    np.testing.assert_array_equal(env.action_space.high, case.action_high)
    np.testing.assert_array_equal(env.action_space.low, np.negative(case.action_high))
    assert env.observation_space.shape == (case.obs_dim,)
    assert env.observation_space.dtype == np.float64
    if case.dt is not None:
        assert env.unwrapped.dt == case.dt
    for name, expected in case.parameters.items():
        value = getattr(env.unwrapped, name)
        if isinstance(expected, np.ndarray):
            np.testing.assert_array_equal(value, expected, err_msg=name)
        else:
            assert value == expected, name


@pytest.mark.parametrize("case", _params(ENVS))
def test_seeding(assert_seeding_reproducible, case: EnvCase) -> None:
    assert_seeding_reproducible(gym.make(case.env_id, **case.seeding))


@pytest.mark.parametrize("case", _params([c for c in ENVS if c.render is not None]))
def test_render_headless(assert_render_ok, case: EnvCase) -> None:
    assert case.render is not None
    assert_render_ok(gym.make(case.env_id, render_mode="rgb_array", **case.render))


@pytest.mark.parametrize("case", _params([c for c in ENVS if c.clips]))
def test_actions_are_clipped_per_axis_and_reported(case: EnvCase) -> None:
    # even axes: above the box; odd axes: inside it, then below it
    env = gym.make(case.env_id)
    env.reset(seed=0)
    high = np.asarray(case.action_high)
    even = np.arange(high.size) % 2 == 0
    for odd in (-0.5 * high, -2.0 * high):
        *_, info = env.step(np.where(even, 3.0 * high, odd))
        np.testing.assert_array_equal(info["applied_action"], np.where(even, high, odd.clip(-high)))


# ---- physics of the ODE environments -------------------------------------------------------
@dataclass(frozen=True)
class PowerCase:
    """dE/dt = ``power(env, z, u)`` at ``n`` random (state, action) pairs drawn by ``sample``."""

    cls: type[Any]
    seed: int
    n: int
    sample: Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]
    power: Callable[[Any, np.ndarray, np.ndarray], float]
    abs_tol: float


def _cart_power(env: Any, z: np.ndarray, u: np.ndarray) -> float:
    """The input's power minus the cart friction's: (u - b x_dot) x_dot."""
    return (u[0] - env.friction * z[1]) * z[1]


POWER = {
    # the ODE is consistent with the Lagrangian energy of a uniform rod on a cart
    "cartpole": PowerCase(
        CartPoleSwingUpEnv,
        0,
        20,
        lambda rng: (rng.normal(size=4) * [1.0, 2.0, 4.0, 3.0], rng.uniform(-10.0, 10.0, size=1)),
        _cart_power,
        1e-6,
    ),
    "cart_double_pendulum": PowerCase(
        CartDoublePendulumEnv,
        1,
        20,
        lambda rng: (
            rng.normal(size=6) * [1.0, 2.0, 4.0, 4.0, 3.0, 3.0],
            rng.uniform(-20.0, 20.0, size=1),
        ),
        _cart_power,
        1e-5,
    ),
    # (u - b theta_dot) theta_dot
    "pendulum": PowerCase(
        PendulumSwingUpEnv,
        3,
        20,
        lambda rng: (rng.normal(size=2) * [4.0, 3.0], rng.uniform(-2.5, 2.5, size=1)),
        lambda env, z, u: (u[0] - env.friction * z[0]) * z[0],
        1e-6,
    ),
    # wheel torque on the wheel-frame relative rate, turntable torque on the turntable rate
    "unicycle": PowerCase(
        UnicycleEnv,
        6,
        10,
        lambda rng: (random_unicycle_state(rng), rng.uniform(-1.0, 1.0, size=2) * [10.0, 50.0]),
        lambda env, z, u: u[1] * (z[2] - z[3]) + u[0] * z[4],
        1e-5,
    ),
}


@pytest.mark.parametrize("case", list(POWER.values()), ids=list(POWER))
def test_power_balance_of_the_dynamics(case: PowerCase) -> None:
    # central difference of the energy along the vector field against the power of the inputs
    # and the friction, at arbitrary states (friction and input included)
    env = case.cls()
    rng = np.random.default_rng(case.seed)
    h = 1e-6
    for _ in range(case.n):
        z, u = case.sample(rng)
        f = env.dynamics(z, u)
        dedt = (env.energy(z + h * f) - env.energy(z - h * f)) / (2.0 * h)
        assert dedt == pytest.approx(case.power(env, z, u), rel=1e-6, abs=case.abs_tol)


@dataclass(frozen=True)
class EnergyCase:
    """A conservative configuration (``kwargs``) started at ``z0`` for ``seconds``: the drift of
    the energy must stay below ``bound`` and drop more than 10-fold (~16 = 2^4 for RK4) when the
    step grows to ``dt / coarse_substeps``, which identifies it as integration error, not a
    non-conservative model. ``moved``: what the motion must have done by the end."""

    cls: type[Any]
    kwargs: dict[str, Any]
    z0: tuple[float, ...]
    seconds: float
    coarse_substeps: int
    bound: float
    moved: Callable[[np.ndarray], bool] | None = None


ENERGY = {
    # vigorous motion (the pole whirls over the top) for 5 s. RK4's global error is O(h^4): with
    # h = 0.01 s and angular rates ~ 5 rad/s, (h * omega)^4 ~ 6e-6, so the drift must be far below
    # 1e-4 J (energy scale m g l / 2 = 1.2 J)
    "cartpole": EnergyCase(
        CartPoleSwingUpEnv, {"friction": 0.0}, (0.0, 1.0, 3.0, 2.0), 5.0, 5, 1e-4
    ),
    # 5 s of chaotic motion with both links whirling. RK4 with h = 0.0025 s: angular rates reach
    # ~15 rad/s, (h * omega)^4 ~ 2e-6, times the energy scale (~4 J) and the number of steps
    # gives a bound of order 1e-4 J
    "cart_double_pendulum": EnergyCase(
        CartDoublePendulumEnv,
        {"friction": 0.0},
        (0.0, 1.0, 3.0, -2.0, 2.0, 2.5),
        5.0,
        10,
        1e-4,
    ),
    # 5 s of large swings (over the top). RK4 with h = 0.01 s and omega ~ 4 rad/s:
    # (h * omega)^4 ~ 3e-6 relative per unit time at worst; < 1e-5 J against an energy scale
    # m g l / 2 = 4.9 J
    "pendulum": EnergyCase(PendulumSwingUpEnv, {"friction": 0.0}, (3.0, 2.0), 5.0, 5, 1e-5),
    # Upright, the uncontrolled unicycle falls within ~1 s, so this uses a configuration in which
    # the equations are stable: the frame hangs below the axle (psif ~ pi; fall detection off).
    # For 3 s it rolls, turns, rocks in roll (up to ~0.9 rad) and spins the turntable, with rates
    # up to ~18 rad/s, exercising every coupling. RK4 with h = 0.01 s: below 1e-3 J (kinetic
    # energy ~50 J); it really moved in roll and spin
    "unicycle": EnergyCase(
        UnicycleEnv,
        {"fall_angle": np.inf},
        (0.5, 0.8, 4.0, -1.0, 8.0, 0, 0, 0.3, 0.3, 0, np.pi - 0.6, 0),
        3.0,
        8,
        1e-3,
        moved=lambda z: abs(z[7]) > 0.05 and abs(z[4]) > 1.0,
    ),
}


def _energy_drift(env: Any, z0: tuple[float, ...], seconds: float) -> tuple[float, np.ndarray]:
    """The largest |E(t) - E(0)| over ``seconds`` without input, and the final state."""
    z = np.array(z0, dtype=np.float64)
    e0 = env.energy(z)
    drift = 0.0
    for _ in range(round(seconds / env.dt)):
        z = env.transition(z, np.zeros(env.action_space.shape))
        drift = max(drift, abs(env.energy(z) - e0))
    return drift, z


@pytest.mark.parametrize("case", list(ENERGY.values()), ids=list(ENERGY))
def test_energy_conservation_without_friction_and_input(case: EnergyCase) -> None:
    fine, z_fine = _energy_drift(case.cls(**case.kwargs), case.z0, case.seconds)
    coarse_env = case.cls(**case.kwargs, n_substeps=case.coarse_substeps)
    coarse, z_coarse = _energy_drift(coarse_env, case.z0, case.seconds)
    if case.moved is not None:
        assert case.moved(z_fine) and case.moved(z_coarse)
    assert fine < case.bound
    assert coarse / fine > 10.0
