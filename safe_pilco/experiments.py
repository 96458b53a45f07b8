"""Experiment configurations: built-in defaults, TOML files and validated overrides.

An experiment is a nested dict (TOML tables). :data:`DEFAULTS` holds every key with its default;
each built-in experiment in :data:`BUILTIN` overrides some of them, and the files in the
repository's ``experiments/`` folder are the same configurations written out as TOML (a test keeps
them in sync). ``safe-pilco run NAME`` works without any file; a TOML file, or ``--set key=value``
overrides, may change any known key. Unknown keys and values of the wrong type are errors that
name the key.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from pathlib import Path
from typing import Any

DEFAULTS: dict[str, Any] = {
    "name": "custom",
    "env": "",
    "env_kwargs": {},
    "seed": 0,
    "horizon": 40,
    "subs": 1,
    "random_rollouts": 1,
    "iterations": 5,
    "normalize": False,
    "angle_dims": [],
    "initial_state": {"mean": [], "std": []},
    "controller": {"type": "rbf", "num_basis": 10, "max_action": [], "squash": "sin"},
    "cost": {
        "type": "saturating",
        "on": "state",
        "target": [],
        "weights": [],
    },
    "model": {
        "restarts": 2,
        "maxiter": 100,
        "noise_floor": 1e-6,
        "max_data": 0,
        # "exact" (MGPR), "sparse" (FITC SparseMGPR with `inducing` points), or "auto": sparse
        # once the data exceed `sparse_above` transitions
        "type": "auto",
        "inducing": 300,
        "sparse_above": 1000,
    },
    # batched: optimise the restarts together in one batched propagation (PILCO.optimize_policy)
    "policy": {"maxiter": 50, "restarts": 1, "initial_restarts": 2, "batched": False},
    "success": {"type": "terminated", "steps": 10, "threshold": 0.2},
    # Safe-PILCO: constraints (g(x) <= 0 safe, raw state units) and the accept/reject rule.
    # Each constraint is a table: {type = "box", low = [...], high = [...], dims = [...],
    # safe_inside = true}, {type = "halfspace", a = [...], b = 0.0} or
    # {type = "circle", center = [...], radius = 1.0, dims = [...]}.
    "safety": {
        "enabled": False,
        "constraints": [],
        "threshold": 0.05,
        "penalty": 1.0,
        "aggregation": "union",
        "max_attempts": 5,
        "increase": 1.5,
        "decrease": 0.75,
        "relax_below": 0.25,
    },
    # Run-time safety filter (safe_pilco.filters) on the safety.constraints: every learned
    # episode's actions pass through it once a model exists; with explore = true the random
    # rollouts after the first are filtered too, by a GP fitted on the random episodes so far.
    "filter": {
        "enabled": False,
        "confidence": 0.95,
        "horizon": 1,
        "slack_penalty": 1e4,
        "explore": False,
    },
    # Chance-constrained GP-MPC (safe_pilco.mpc) instead of policy search in learned episodes:
    # tracks cost.target; empty state_weights take cost.weights, empty action_weights 0.01.
    "mpc": {
        "enabled": False,
        "horizon": 10,
        "iterations": 3,
        "confidence": 0.95,
        "state_weights": [],
        "action_weights": [],
        "terminal_weight": 1.0,
        "slack_penalty": 1e4,
    },
    "threads": 2,
}

_LINEAR_CARS: dict[str, Any] = {
    "name": "linear-cars",
    "env": "SafePilco/LinearCars-v0",
    "horizon": 25,
    "random_rollouts": 5,
    "iterations": 6,
    "initial_state": {"mean": [-6.0, 1.0, -5.0, 1.0], "std": [0.03, 0.03, 0.03, 0.03]},
    "controller": {"type": "rbf", "num_basis": 40, "max_action": [0.4]},
    # progress of car 1: a saturating cost pulling x1 towards 6 m (width 4 m)
    "cost": {"target": [6.0, 0.0, 0.0, 0.0], "weights": [0.0625, 0.0, 0.0, 0.0]},
    "model": {"noise_floor": 1e-6},
    "success": {"type": "final_cost", "steps": 5, "threshold": 0.5},
    "safety": {
        "enabled": True,
        # unsafe when both cars are inside the crossing: |x1| < 1 and |x2| < 1
        "constraints": [
            {
                "type": "box",
                "low": [-1.0, -1.0],
                "high": [1.0, 1.0],
                "dims": [0, 2],
                "safe_inside": False,
            }
        ],
        "threshold": 0.05,
        "penalty": 300.0,
    },
}

_OBSTACLE: dict[str, Any] = {
    "name": "obstacle-avoidance",
    "env": "SafePilco/ObstacleNavigation-v0",
    "horizon": 40,
    "random_rollouts": 3,
    "iterations": 8,
    "initial_state": {"mean": [0.0, 0.0, 0.0, 0.0], "std": [0.05, 0.05, 0.01, 0.01]},
    "controller": {"type": "rbf", "num_basis": 30, "max_action": [1.0, 1.0]},
    # reach the goal (4, 4): saturating cost on the position, width 1.5 m
    "cost": {"target": [4.0, 4.0, 0.0, 0.0], "weights": [0.444, 0.444, 0.0, 0.0]},
    "success": {"type": "final_cost", "steps": 5, "threshold": 0.2},
    "safety": {
        "enabled": True,
        "constraints": [{"type": "circle", "center": [2.0, 2.0], "radius": 0.8, "dims": [0, 1]}],
        "threshold": 0.1,
        "penalty": 30.0,
    },
}

_CARTPOLE: dict[str, Any] = {
    "name": "cartpole-swingup",
    "env": "SafePilco/CartPoleSwingUp-v0",
    "horizon": 40,
    "random_rollouts": 1,
    "iterations": 15,
    "angle_dims": [3],
    "initial_state": {"mean": [0.0, 0.0, 0.0, 0.0], "std": [0.1, 0.1, 0.1, 0.1]},
    "controller": {"type": "rbf", "num_basis": 50, "max_action": [10.0], "squash": "sat"},
    # features [x, ẋ, θ̇, θ, sin θ, cos θ]; tip distance² = (x + l sin θ)² + l²(cos θ + 1)²
    # with l = 0.5 m, width σ_c = 0.25 m: W = Cᵀ C / σ_c² on (x, sin θ, cos θ).
    "cost": {
        "on": "features",
        "target": [0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
        "weights": [
            [16.0, 0.0, 0.0, 0.0, 8.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [8.0, 0.0, 0.0, 0.0, 4.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 4.0],
        ],
    },
    "success": {"type": "final_cost", "steps": 10, "threshold": 0.2},
}

_OBSTACLE_MPC: dict[str, Any] = {
    **_OBSTACLE,
    "name": "obstacle-avoidance-mpc",
    # no policy search: GP-MPC on the model refitted before every learned episode
    "safety": {**_OBSTACLE["safety"], "enabled": False},
    "mpc": {
        "enabled": True,
        "horizon": 10,
        "iterations": 3,
        "confidence": 0.95,
        "state_weights": [1.0, 1.0, 0.1, 0.1],
        "action_weights": [0.05, 0.05],
    },
}

BUILTIN: dict[str, dict[str, Any]] = {
    "mountain-car": {
        "name": "mountain-car",
        "env": "SafePilco/MountainCarFixedStart-v0",
        "horizon": 25,
        "subs": 5,
        "random_rollouts": 5,
        "iterations": 5,
        "normalize": True,
        "initial_state": {"mean": [-0.5, 0.0], "std": [0.05, 0.005]},
        "controller": {"type": "rbf", "num_basis": 25, "max_action": [1.0]},
        "cost": {"target": [0.5, 0.0], "weights": [8.0, 0.0]},
        "policy": {"maxiter": 40, "restarts": 1, "initial_restarts": 2},
        "success": {"type": "terminated"},
    },
    "pendulum-swingup": {
        "name": "pendulum-swingup",
        "env": "SafePilco/PendulumSwingUp-v0",
        "horizon": 40,
        "random_rollouts": 2,
        "iterations": 10,
        "angle_dims": [1],
        "initial_state": {"mean": [0.0, 0.0], "std": [0.1, 0.1]},
        "controller": {"type": "rbf", "num_basis": 20, "max_action": [2.5]},
        # features [θ̇, θ, sin θ, cos θ]; tip distance² = l²(sin²θ + (cos θ + 1)²), l = 1 m,
        # width 0.5 m (PILCO's pendulum scenario).
        "cost": {
            "on": "features",
            "target": [0.0, 0.0, 0.0, -1.0],
            "weights": [0.0, 0.0, 4.0, 4.0],
        },
        "success": {"type": "final_cost", "steps": 10, "threshold": 0.2},
    },
    "cartpole-swingup": _CARTPOLE,
    "cart-double-pendulum": {
        "name": "cart-double-pendulum",
        "env": "SafePilco/CartDoublePendulum-v0",
        "horizon": 100,
        "random_rollouts": 1,
        "iterations": 20,
        "angle_dims": [4, 5],
        "initial_state": {"mean": [0.0] * 6, "std": [0.1] * 6},
        "controller": {"type": "rbf", "num_basis": 200, "max_action": [20.0], "squash": "sat"},
        # features [x, ẋ, θ̇1, θ̇2, θ1, θ2, sin θ1, sin θ2, cos θ1, cos θ2]; tip distance² with
        # l1 = l2 = 0.6 m: (x + l1 sin θ1 + l2 sin θ2)² + (l1 cos θ1 + l2 cos θ2 + l1 + l2)²,
        # width 0.5 m (W = Cᵀ C / σ_c²).
        "cost": {
            "on": "features",
            "target": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0],
            "weights": [
                [4.0, 0, 0, 0, 0, 0, 2.4, 2.4, 0, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                [2.4, 0, 0, 0, 0, 0, 1.44, 1.44, 0, 0],
                [2.4, 0, 0, 0, 0, 0, 1.44, 1.44, 0, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 1.44, 1.44],
                [0, 0, 0, 0, 0, 0, 0, 0, 1.44, 1.44],
            ],
        },
        # PILCO's setting for this task: a sparse GP with 400 inducing inputs
        "model": {"max_data": 1500, "inducing": 400},
        "success": {"type": "final_cost", "steps": 20, "threshold": 0.2},
    },
    "unicycle": {
        "name": "unicycle",
        "env": "SafePilco/Unicycle-v0",
        "env_kwargs": {"terminate_on_fall": False},
        "horizon": 67,
        "random_rollouts": 2,
        "iterations": 15,
        "initial_state": {
            "mean": [0.0] * 12,
            "std": [0.02] * 5 + [0.1, 0.1] + [0.02] * 5,
        },
        "controller": {"type": "linear", "max_action": [10.0, 50.0], "squash": "sat"},
        # Stay upright: saturating cost (width 1 m) of the small-angle displacement of the
        # turntable centre, d² ≈ (rw + r)² θ² + r² ψf² with rw + r = 1.035 m, r = 0.81 m
        # (roll θ is state 7, frame pitch ψf state 10).
        "cost": {
            "target": [0.0] * 12,
            "weights": [0.0] * 7 + [1.071, 0.0, 0.0, 0.656, 0.0],
        },
        "success": {"type": "final_cost", "steps": 10, "threshold": 0.2},
    },
    "cartpole-limited": {
        **{k: v for k, v in _CARTPOLE.items() if k != "name"},
        "name": "cartpole-limited",
        # the track is limited to |x| <= 0.7 m: g(x) = |x| - 0.7 <= 0 is safe
        "env_kwargs": {"x_limit": 0.7},
        "safety": {
            "enabled": True,
            "constraints": [{"type": "box", "low": [-0.7], "high": [0.7], "dims": [0]}],
            "threshold": 0.2,
            "penalty": 10.0,
        },
    },
    "linear-cars": _LINEAR_CARS,
    # gymnasium's MuJoCo Swimmer-v5 (optional extra [mujoco]); state
    # [x, θ, φ1, φ2, ẋ, ẏ, θ̇, φ̇1, φ̇2], joint angles φ kept within ±95° (Safe-PILCO's swimmer).
    "safe-swimmer": {
        "name": "safe-swimmer",
        "env": "SafePilco/SafeSwimmer-v0",
        "horizon": 25,
        "subs": 2,
        "random_rollouts": 2,
        "iterations": 12,
        "normalize": True,
        # gymnasium's reset noise is uniform on ±0.1: standard deviation 0.1 / √3
        "initial_state": {"mean": [0.0] * 9, "std": [0.0577] * 9},
        "controller": {"type": "rbf", "num_basis": 30, "max_action": [1.0, 1.0]},
        # swim forward: a saturating cost pulling the tip to x = 1 m (width 1 m)
        "cost": {"target": [1.0] + [0.0] * 8, "weights": [1.0] + [0.0] * 8},
        "success": {"type": "final_cost", "steps": 5, "threshold": 0.2},
        "safety": {
            "enabled": True,
            # |φ1|, |φ2| <= 95° = 1.6581 rad
            "constraints": [
                {"type": "box", "low": [-1.6581, -1.6581], "high": [1.6581, 1.6581], "dims": [2, 3]}
            ],
            "threshold": 0.2,
            "penalty": 10.0,
        },
    },
    "linear-cars-unsafe": {
        **_LINEAR_CARS,
        "name": "linear-cars-unsafe",
        "safety": {**_LINEAR_CARS["safety"], "enabled": False},
    },
    "obstacle-avoidance": _OBSTACLE,
    "obstacle-avoidance-mpc": _OBSTACLE_MPC,
    "obstacle-avoidance-multi": {
        **_OBSTACLE,
        "name": "obstacle-avoidance-multi",
        "env_kwargs": {"obstacles": [[1.5, 1.2, 0.6], [2.6, 2.8, 0.6]]},
        "safety": {
            **_OBSTACLE["safety"],
            "constraints": [
                {"type": "circle", "center": [1.5, 1.2], "radius": 0.6, "dims": [0, 1]},
                {"type": "circle", "center": [2.6, 2.8], "radius": 0.6, "dims": [0, 1]},
            ],
        },
    },
}


class ConfigError(ValueError):
    """An experiment configuration is invalid; the message names the key."""


def list_experiments() -> list[str]:
    return sorted(BUILTIN)


def _merge(base: dict[str, Any], update: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in update.items():
        path = f"{prefix}{key}"
        if key not in base:
            raise ConfigError(
                f"{path}: unknown configuration key (known: {', '.join(sorted(base))})"
            )
        if isinstance(base[key], dict) and key != "env_kwargs":
            if not isinstance(value, dict):
                raise ConfigError(f"{path}: expected a table, got {value!r}")
            out[key] = _merge(base[key], value, prefix=f"{path}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(config: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides (values in TOML syntax; bare words are strings)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        update: dict[str, Any] = {}
        node = update
        for p in parts[:-1]:
            node[p] = {}
            node = node[p]
        node[parts[-1]] = _parse_value(text.strip())
        config = (
            _merge(config, update)
            if parts[0] != "env_kwargs"
            else _merge_env_kwargs(config, parts, node[parts[-1]])
        )
    return config


def _merge_env_kwargs(config: dict[str, Any], parts: list[str], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(config)
    if len(parts) != 2:
        raise ConfigError(f"{'.'.join(parts)}: expected env_kwargs.NAME=value")
    out["env_kwargs"][parts[1]] = value
    return out


def load_experiment(name_or_path: str, overrides: list[str] | None = None) -> dict[str, Any]:
    """A validated configuration from a built-in name or a TOML file, with overrides applied."""
    path = Path(name_or_path)
    if name_or_path in BUILTIN:
        config = _merge(DEFAULTS, BUILTIN[name_or_path])
    elif path.suffix == ".toml" and path.is_file():
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
        config = _merge(DEFAULTS, data)
    else:
        raise ConfigError(
            f"experiment {name_or_path!r}: not a built-in experiment ({', '.join(list_experiments())}) "
            "nor an existing .toml file"
        )
    config = apply_overrides(config, overrides or [])
    validate(config)
    return config


#: A run name: it becomes a folder name under ``runs/``, so no separators and no leading dot.
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}")


def _check(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise ConfigError(f"{key}: {message}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(v: Any) -> bool:
    return isinstance(v, list) and all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
    )


def validate(config: dict[str, Any]) -> None:
    """Check types and ranges; raises :class:`ConfigError` naming the key."""
    _check(
        isinstance(config["env"], str) and bool(config["env"]), "env", "expected an environment id"
    )
    _check(
        isinstance(config["name"], str) and bool(_NAME.fullmatch(config["name"])),
        "name",
        "expected a plain name of letters, digits, '.', '_' and '-' that does not start with '.' "
        f"(it names the run directory; no path separators), got {config['name']!r}",
    )
    for key in ("seed", "horizon", "subs", "random_rollouts", "iterations", "threads"):
        _check(_is_int(config[key]), key, f"expected an integer, got {config[key]!r}")
    _check(config["seed"] >= 0, "seed", "expected >= 0")
    _check(config["horizon"] >= 1, "horizon", "expected >= 1")
    _check(config["subs"] >= 1, "subs", "expected >= 1")
    _check(config["random_rollouts"] >= 1, "random_rollouts", "expected >= 1")
    _check(config["iterations"] >= 0, "iterations", "expected >= 0")
    _check(config["threads"] >= 1, "threads", "expected >= 1")
    _check(isinstance(config["normalize"], bool), "normalize", "expected true or false")
    _check(
        isinstance(config["angle_dims"], list)
        and all(_is_int(a) and a >= 0 for a in config["angle_dims"]),
        "angle_dims",
        "expected a list of state indices",
    )
    _check(isinstance(config["env_kwargs"], dict), "env_kwargs", "expected a table")
    init = config["initial_state"]
    _check(_numbers(init["mean"]), "initial_state.mean", "expected a list of numbers")
    _check(
        _numbers(init["std"])
        and len(init["std"]) == len(init["mean"])
        and all(s >= 0 for s in init["std"]),
        "initial_state.std",
        "expected a list of non-negative numbers as long as initial_state.mean",
    )
    ctrl = config["controller"]
    _check(
        ctrl["type"] in ("rbf", "linear"),
        "controller.type",
        f"expected 'rbf' or 'linear', got {ctrl['type']!r}",
    )
    _check(
        _is_int(ctrl["num_basis"]) and ctrl["num_basis"] >= 1,
        "controller.num_basis",
        "expected an integer >= 1",
    )
    _check(
        ctrl["squash"] in ("sin", "sat"),
        "controller.squash",
        f"expected 'sin' or 'sat', got {ctrl['squash']!r}",
    )
    _check(
        _numbers(ctrl["max_action"]) and all(a > 0 for a in ctrl["max_action"]),
        "controller.max_action",
        "expected a list of positive numbers (empty: the environment's action bounds)",
    )
    cost = config["cost"]
    _check(
        cost["type"] in ("saturating", "quadratic"),
        "cost.type",
        f"expected 'saturating' or 'quadratic', got {cost['type']!r}",
    )
    _check(
        cost["on"] in ("state", "features"),
        "cost.on",
        f"expected 'state' or 'features', got {cost['on']!r}",
    )
    _check(_numbers(cost["target"]), "cost.target", "expected a list of numbers")
    w = cost["weights"]
    _check(
        _numbers(w)
        or (
            isinstance(w, list)
            and all(_numbers(row) for row in w)
            and len({len(row) for row in w}) <= 1
        ),
        "cost.weights",
        "expected a list of numbers (diagonal) or a list of rows of equal length",
    )
    model = config["model"]
    for key, low, note in (
        ("restarts", 1, ""),
        ("maxiter", 1, ""),
        ("max_data", 0, " (0: no limit)"),
        ("inducing", 1, ""),
        ("sparse_above", 0, ""),
    ):
        _check(
            _is_int(model[key]) and model[key] >= low,
            f"model.{key}",
            f"expected an integer >= {low}{note}",
        )
    _check(
        _number(model["noise_floor"]) and model["noise_floor"] >= 0,
        "model.noise_floor",
        "expected a number >= 0",
    )
    _check(
        model["type"] in ("auto", "exact", "sparse"),
        "model.type",
        f"expected 'auto', 'exact' or 'sparse', got {model['type']!r}",
    )
    pol = config["policy"]
    for key in ("maxiter", "restarts", "initial_restarts"):
        _check(_is_int(pol[key]) and pol[key] >= 1, f"policy.{key}", "expected an integer >= 1")
    _check(isinstance(pol["batched"], bool), "policy.batched", "expected true or false")
    safety = config["safety"]
    _check(isinstance(safety["enabled"], bool), "safety.enabled", "expected true or false")
    _check(
        isinstance(safety["constraints"], list),
        "safety.constraints",
        f"expected a list of constraint tables, got {safety['constraints']!r}",
    )
    if safety["enabled"]:
        _check(
            bool(safety["constraints"]),
            "safety.constraints",
            "expected at least one constraint when safety.enabled",
        )
    for i, spec in enumerate(safety["constraints"]):  # also built (for the risk) when disabled
        key = f"safety.constraints[{i}]"
        _check(
            isinstance(spec, dict) and spec.get("type") in ("box", "halfspace", "circle"),
            f"{key}.type",
            "expected a table with type 'box', 'halfspace' or 'circle'",
        )
    _check(
        _number(safety["threshold"]) and 0 < safety["threshold"] < 1,
        "safety.threshold",
        "expected 0 < ε < 1",
    )
    _check(
        _number(safety["penalty"]) and safety["penalty"] > 0,
        "safety.penalty",
        "expected λ > 0",
    )
    _check(
        safety["aggregation"] in ("union", "independent", "max"),
        "safety.aggregation",
        "expected 'union', 'independent' or 'max'",
    )
    _check(
        _is_int(safety["max_attempts"]) and safety["max_attempts"] >= 1,
        "safety.max_attempts",
        "expected an integer >= 1",
    )
    _check(
        _number(safety["increase"]) and safety["increase"] > 1,
        "safety.increase",
        "expected > 1",
    )
    _check(
        _number(safety["decrease"]) and 0 < safety["decrease"] <= 1,
        "safety.decrease",
        "expected in (0, 1]",
    )
    _check(
        _number(safety["relax_below"]) and 0 < safety["relax_below"] <= 1,
        "safety.relax_below",
        "expected in (0, 1]",
    )
    _validate_filter_and_mpc(config)
    succ = config["success"]
    _check(
        succ["type"] in ("terminated", "final_cost", "no_termination"),
        "success.type",
        f"expected 'terminated', 'final_cost' or 'no_termination', got {succ['type']!r}",
    )
    _check(
        _is_int(succ["steps"]) and succ["steps"] >= 1, "success.steps", "expected an integer >= 1"
    )
    _check(_number(succ["threshold"]), "success.threshold", "expected a finite number")


def _validate_filter_and_mpc(config: dict[str, Any]) -> None:
    filt, mpc = config["filter"], config["mpc"]
    for table, spec in (("filter", filt), ("mpc", mpc)):
        _check(isinstance(spec["enabled"], bool), f"{table}.enabled", "expected true or false")
        if spec["enabled"]:
            _check(
                bool(config["safety"]["constraints"]),
                "safety.constraints",
                f"expected at least one constraint when {table}.enabled",
            )
        c = spec["confidence"]
        _check(
            isinstance(c, int | float) and 0 < c < 1, f"{table}.confidence", "expected 0 < 1-δ < 1"
        )
        _check(
            _is_int(spec["horizon"]) and spec["horizon"] >= 1,
            f"{table}.horizon",
            "expected an integer >= 1",
        )
        p = spec["slack_penalty"]
        _check(isinstance(p, int | float) and p > 0, f"{table}.slack_penalty", "expected > 0")
    _check(isinstance(filt["explore"], bool), "filter.explore", "expected true or false")
    _check(
        _is_int(mpc["iterations"]) and mpc["iterations"] >= 1,
        "mpc.iterations",
        "expected an integer >= 1",
    )
    sw = mpc["state_weights"]
    _check(
        _numbers(sw) or (isinstance(sw, list) and all(_numbers(row) for row in sw)),
        "mpc.state_weights",
        "expected a list of numbers (diagonal) or a list of rows (empty: cost.weights)",
    )
    _check(
        _numbers(mpc["action_weights"]) and all(w > 0 for w in mpc["action_weights"]),
        "mpc.action_weights",
        "expected a list of positive numbers (empty: 0.01 per action)",
    )
    tw = mpc["terminal_weight"]
    _check(isinstance(tw, int | float) and tw >= 0, "mpc.terminal_weight", "expected >= 0")
    _check(
        not (mpc["enabled"] and config["cost"]["on"] != "state"),
        "mpc.enabled",
        "GP-MPC tracks cost.target on the state: expected cost.on = 'state'",
    )


def to_toml(config: dict[str, Any]) -> str:
    """Write a configuration as TOML (scalars, lists and one level of nested tables)."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{kk} = {value(vv)}" for kk, vv in v.items()) + "}"
        raise TypeError(f"cannot write {v!r} as TOML")

    lines = [f"{k} = {value(v)}" for k, v in config.items() if not isinstance(v, dict)]
    for k, v in config.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines.extend(f"{kk} = {value(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"
