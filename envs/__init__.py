"""Gymnasium environments of the safe_pilco project (importable as ``safe_pilco_envs``).

Importing this package registers every environment with gymnasium under the ``SafePilco``
namespace (idempotent: importing again or calling :func:`register_envs` again neither fails nor
warns)::

    import gymnasium
    import safe_pilco_envs  # noqa: F401

    env = gymnasium.make("SafePilco/CartPoleSwingUp-v0", render_mode="rgb_array")

========================================  ==============================  =========
id                                        class / entry point             max steps
========================================  ==============================  =========
``SafePilco/CartPoleSwingUp-v0``          :class:`CartPoleSwingUpEnv`     40
``SafePilco/CartDoublePendulum-v0``       :class:`CartDoublePendulumEnv`  100
``SafePilco/PendulumSwingUp-v0``          :class:`PendulumSwingUpEnv`     40
``SafePilco/Unicycle-v0``                 :class:`UnicycleEnv`            67
``SafePilco/LinearCars-v0``               :class:`LinearCarsEnv`          25
``SafePilco/ObstacleNavigation-v0``       :class:`ObstacleNavigationEnv`  40
``SafePilco/MountainCarFixedStart-v0``    wrapper of gymnasium's env      999
``SafePilco/PendulumFixedStart-v0``       wrapper of gymnasium's env      200
``SafePilco/SafeSwimmer-v0``              :class:`SafeSwimmerEnv` (MuJoCo) 1000
========================================  ==============================  =========
"""

from __future__ import annotations

import gymnasium

from .cart_double_pendulum import CartDoublePendulumEnv
from .cartpole import CartPoleSwingUpEnv
from .linear_cars import LinearCarsEnv
from .obstacle_navigation import ObstacleNavigationEnv
from .pendulum import PendulumSwingUpEnv
from .swimmer import SafeSwimmerEnv
from .unicycle import UnicycleEnv
from .wrappers import (
    MountainCarFixedStart,
    PendulumFixedStart,
    make_mountain_car_fixed_start,
    make_pendulum_fixed_start,
)

__all__ = [
    "ENV_IDS",
    "CartDoublePendulumEnv",
    "CartPoleSwingUpEnv",
    "LinearCarsEnv",
    "MountainCarFixedStart",
    "ObstacleNavigationEnv",
    "PendulumFixedStart",
    "PendulumSwingUpEnv",
    "SafeSwimmerEnv",
    "UnicycleEnv",
    "make_mountain_car_fixed_start",
    "make_pendulum_fixed_start",
    "register_envs",
]

#: (id, "module:attribute" relative to this package, max_episode_steps)
_REGISTRY: tuple[tuple[str, str, int], ...] = (
    ("SafePilco/CartPoleSwingUp-v0", "cartpole:CartPoleSwingUpEnv", 40),
    ("SafePilco/CartDoublePendulum-v0", "cart_double_pendulum:CartDoublePendulumEnv", 100),
    ("SafePilco/PendulumSwingUp-v0", "pendulum:PendulumSwingUpEnv", 40),
    ("SafePilco/Unicycle-v0", "unicycle:UnicycleEnv", 67),
    ("SafePilco/LinearCars-v0", "linear_cars:LinearCarsEnv", 25),
    ("SafePilco/ObstacleNavigation-v0", "obstacle_navigation:ObstacleNavigationEnv", 40),
    ("SafePilco/MountainCarFixedStart-v0", "wrappers:make_mountain_car_fixed_start", 999),
    ("SafePilco/PendulumFixedStart-v0", "wrappers:make_pendulum_fixed_start", 200),
    ("SafePilco/SafeSwimmer-v0", "swimmer:make_safe_swimmer", 1000),
)

#: every id this package registers
ENV_IDS: tuple[str, ...] = tuple(env_id for env_id, _, _ in _REGISTRY)


def register_envs() -> None:
    """Register the package's environments with gymnasium; ids already registered are skipped."""
    for env_id, target, max_steps in _REGISTRY:
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"{__name__}.{target}",
            max_episode_steps=max_steps,
        )


register_envs()
