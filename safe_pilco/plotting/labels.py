"""Axis labels of the state coordinates of the known environments (name and unit).

Environments not listed here, and coordinates beyond those listed, are labelled ``x_d`` in raw
units.
"""

from __future__ import annotations

from typing import Any

#: (name, unit) of each state coordinate of the known environments.
STATE_LABELS: dict[str, tuple[tuple[str, str], ...]] = {
    "SafePilco/CartPoleSwingUp-v0": (
        ("cart position $x$", "m"),
        ("cart velocity $\\dot x$", "m/s"),
        ("pole angular velocity $\\dot\\theta$", "rad/s"),
        ("pole angle $\\theta$", "rad"),
    ),
    "SafePilco/PendulumSwingUp-v0": (
        ("angular velocity $\\dot\\theta$", "rad/s"),
        ("angle $\\theta$", "rad"),
    ),
    "SafePilco/LinearCars-v0": (
        ("car 1 position $x_1$", "m"),
        ("car 1 velocity $v_1$", "m/s"),
        ("car 2 position $x_2$", "m"),
        ("car 2 velocity $v_2$", "m/s"),
    ),
    "SafePilco/ObstacleNavigation-v0": (
        ("position $p_x$", "m"),
        ("position $p_y$", "m"),
        ("velocity $v_x$", "m/s"),
        ("velocity $v_y$", "m/s"),
    ),
    "SafePilco/MountainCarFixedStart-v0": (("position", "m"), ("velocity", "m/s")),
    "SafePilco/PendulumFixedStart-v0": (
        ("angle $\\theta$ (0 upright)", "rad"),
        ("angular velocity $\\dot\\theta$", "rad/s"),
    ),
    "SafePilco/CartDoublePendulum-v0": (
        ("cart position $x$", "m"),
        ("cart velocity $\\dot x$", "m/s"),
        ("$\\dot\\theta_1$", "rad/s"),
        ("$\\dot\\theta_2$", "rad/s"),
        ("$\\theta_1$", "rad"),
        ("$\\theta_2$", "rad"),
    ),
    "SafePilco/Unicycle-v0": (
        *((f"$\\dot\\{a}$", "rad/s") for a in ("theta", "phi", "psi_w", "psi_f", "psi_t")),
        ("$x$", "m"),
        ("$y$", "m"),
        *((f"$\\{a}$", "rad") for a in ("theta", "phi", "psi_w", "psi_f", "psi_t")),
    ),
}


def state_label(config: dict[str, Any], d: int, prefix: str = "") -> str:
    """Axis label of state coordinate ``d`` with its unit (``x[d] (raw units)`` if unknown).

    Example:
        >>> state_label({"env": "SafePilco/CartPoleSwingUp-v0"}, 0)
        'cart position $x$ [m]'
        >>> state_label({}, 2, prefix="final ")
        'final state $x_{2}$ [raw units]'
    """
    known = STATE_LABELS.get(str(config.get("env", "")), ())
    if d < len(known):
        name, unit = known[d]
        return f"{prefix}{name} [{unit}]"
    return f"{prefix}state $x_{{{d}}}$ [raw units]"


def state_name(config: dict[str, Any], d: int) -> str:
    """The name of state coordinate ``d`` without its unit (``x_d`` if unknown).

    Example:
        >>> state_name({"env": "SafePilco/CartPoleSwingUp-v0"}, 0), state_name({}, 3)
        ('cart position $x$', '$x_{3}$')
    """
    known = STATE_LABELS.get(str(config.get("env", "")), ())
    return known[d][0] if d < len(known) else f"$x_{{{d}}}$"


def state_unit(config: dict[str, Any], d: int) -> str:
    """The unit of state coordinate ``d`` (``raw units`` if unknown).

    Example:
        >>> state_unit({"env": "SafePilco/CartPoleSwingUp-v0"}, 0), state_unit({}, 0)
        ('m', 'raw units')
    """
    known = STATE_LABELS.get(str(config.get("env", "")), ())
    return known[d][1] if d < len(known) else "raw units"
