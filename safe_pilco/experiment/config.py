"""Experiment configurations: built-in defaults, TOML files and validated overrides.

An experiment is a nested dict (TOML tables). :data:`DEFAULTS` holds every key with its default;
each built-in experiment in :data:`BUILTIN` overrides some of them, and the files in the
repository's ``experiments/`` folder are the same configurations written out as TOML (a test keeps
them in sync). ``safe-pilco run NAME`` works without any file; a TOML file, or ``--set key=value``
overrides, may change any known key. Unknown keys and values of the wrong type are errors that
name the key.

Every size that multiplies work or memory has an upper bound (:data:`INT_BOUNDS`, the list bounds
:data:`MAX_DIM` and :data:`MAX_CONSTRAINTS`, and the totals :data:`MAX_TRANSITIONS`,
:data:`MAX_MODEL_DATA` and :data:`MAX_EXACT_DATA`), generous for every real PILCO use but low
enough that a typo such as ``horizon = 1000000000`` is a :class:`ConfigError` instead of a run
that grows its memory without end.
"""

from __future__ import annotations

import copy
import math
import os
import re
import stat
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
    "policy": {"maxiter": 50, "restarts": 1, "initial_restarts": 2},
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
    # Run-time safety filter (safe_pilco.safety.filter) on the safety.constraints: every learned
    # episode's actions pass through it once a model exists; with explore = true the random
    # rollouts after the first are filtered too, by a GP fitted on the random episodes so far.
    "filter": {
        "enabled": False,
        "confidence": 0.95,
        "horizon": 1,
        "slack_penalty": 1e4,
        "explore": False,
    },
    # Chance-constrained GP-MPC (safe_pilco.safety.mpc) instead of policy search in learned episodes:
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


# ------------------------------------------------------------------------------------- bounds
# Upper bounds on the sizes that multiply work or memory. Each is generous for every real PILCO
# use: pilco-matlab's largest scenario (cart-double-pendulum) has horizon 100 at dt = 0.05,
# 200 RBF centres and a FITC GP with 400 inducing inputs; MuJoCo tasks run ~1000 steps.

#: State, feature and action dimensions: the length of initial_state.mean (and std),
#: cost.target, each row and the number of rows of cost.weights, controller.max_action,
#: angle_dims, mpc.state_weights (rows and columns), mpc.action_weights and each list inside a
#: safety.constraints table. The largest real PILCO state has 12 dimensions (unicycle) and
#: MuJoCo's largest observation (Humanoid) 348-376; the GP has one output per dimension and its
#: moment matching one term per output pair, so more than 1000 is no real use.
MAX_DIM = 1_000
#: safety.constraints: each adds a violation probability per predicted step; Safe-PILCO's
#: examples use one or two.
MAX_CONSTRAINTS = 100
#: horizon × (random_rollouts + iterations), every transition the run records (rejected
#: iterations record none): all are kept in memory, in data.npz and in episodes/. A MuJoCo-scale
#: PILCO run (horizon 1000, 100 episodes) is 1e5; 1e6 transitions of a 20-dimensional state are
#: ~0.4 GB of arrays.
MAX_TRANSITIONS = 1_000_000
#: The most data a sparse GP (model.type "sparse", or "auto" above sparse_above) is fitted to:
#: model.max_data, or every transition when model.max_data = 0. FITC holds (outputs, M, n)
#: matrices: at n = 1e5 and M = 300 that is 240 MB per output and matrix. Also the upper bound of
#: model.max_data itself.
MAX_MODEL_DATA = 100_000
#: The most data the exact GP (model.type "exact") is fitted to, and the upper bound of
#: model.sparse_above (so "auto" never fits an exact GP to more): its (n, n) kernel matrices take
#: 800 MB per output at n = 1e4 and a rollout's prediction time grows as n² (3.9 s at n = 3000 on
#: the CI machine, docs/performance.md, so ~45 s at 1e4, per evaluation of the policy search).
MAX_EXACT_DATA = 10_000

#: TOML's largest integer: the bound of the integer keys that multiply no work or memory,
#: ``seed`` (only hashed into the generators' seeds) and ``success.steps`` (only compared with an
#: episode's length; more than the horizon can never be met, which is the user's choice), so
#: that the run's config.toml stays valid TOML.
TOML_INT_MAX = 2**63 - 1

#: The integer keys: (lowest, highest, note on the lowest), with why each upper bound.
INT_BOUNDS: dict[str, tuple[int, int, str]] = {
    "seed": (0, TOML_INT_MAX, ""),
    # MuJoCo's 1000-step episodes ×10 (pilco-matlab's longest: 100); memory of a rollout's
    # propagation grows with it, the total data too (MAX_TRANSITIONS)
    "horizon": (1, 10_000, ""),
    # action repeat: environment steps per decision (work only; the state is recorded once per
    # decision). The built-ins use <= 5 and MuJoCo's frame skips 1-5; 1000 allows e.g. a 1 ms
    # simulator step under a 1 s decision.
    "subs": (1, 1_000, ""),
    # PILCO uses 1-5 random episodes; the total data is capped by MAX_TRANSITIONS as well
    "random_rollouts": (1, 1_000, ""),
    # pilco-matlab learns in 15-20 episodes; each iteration is a policy search of minutes, so
    # 1000 is weeks of work. The total data is capped by MAX_TRANSITIONS as well.
    "iterations": (0, 1_000, ""),
    # torch intra-op threads: more than any machine's hardware threads (2 × 192 cores × 2 = 768)
    "threads": (1, 1_024, ""),
    # 5× pilco-matlab's largest RBF controller (200); its moment matching costs O(N²) per step
    "controller.num_basis": (1, 1_000, ""),
    # each restart is a whole fit; PILCO uses 1-2
    "model.restarts": (1, 100, ""),
    # optimiser iterations (work only); pilco-matlab trains the GP with 300-500 line searches
    "model.maxiter": (1, 100_000, ""),
    "model.max_data": (0, MAX_MODEL_DATA, " (0: no limit)"),
    # 5× pilco-matlab's 400; the sparse GP's prediction with M inducing inputs costs the exact
    # GP's at n = M, so this stays well below MAX_EXACT_DATA
    "model.inducing": (1, 2_000, ""),
    "model.sparse_above": (0, MAX_EXACT_DATA, ""),
    # optimiser iterations (work only); pilco-matlab's policy search uses 150-300 line searches
    "policy.maxiter": (1, 100_000, ""),
    # restarts of the policy search (one after the other: work grows with them); PILCO uses 1-3
    "policy.restarts": (1, 100, ""),
    "policy.initial_restarts": (1, 100, ""),
    # each attempt is a policy search; the default is 5
    "safety.max_attempts": (1, 100, ""),
    # look-ahead of the safety filter, solved at every step: work per episode ∝ horizon × this
    "filter.horizon": (1, 1_000, ""),
    # GP-MPC look-ahead, solved at every step; the GP-MPC literature uses 10-50
    "mpc.horizon": (1, 1_000, ""),
    # optimiser iterations per MPC step (work only); the default is 3
    "mpc.iterations": (1, 1_000, ""),
    "success.steps": (1, TOML_INT_MAX, ""),
}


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


def complete_config(table: dict[str, Any]) -> dict[str, Any]:
    """A configuration table (from TOML) completed with :data:`DEFAULTS`; unknown keys are a
    :class:`ConfigError` naming them. Not validated (see :func:`validate`).

    ``policy.batched``, a key of earlier versions that run directories' ``config.toml`` may
    hold, is dropped when ``false`` (what every run now does) and refused otherwise.
    """
    return _merge(DEFAULTS, _without_removed_keys(table))


def _without_removed_keys(table: dict[str, Any]) -> dict[str, Any]:
    """``table`` without ``policy.batched = false``; :class:`ConfigError` for any other value."""
    policy = table.get("policy")
    if not isinstance(policy, dict) or "batched" not in policy:
        return table
    if policy["batched"] is not False:
        raise ConfigError(
            "policy.batched: batched restarts were removed (sequential restarts give the same "
            "policies); delete the key"
        )
    return {**table, "policy": {k: v for k, v in policy.items() if k != "batched"}}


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
        parts = [p.strip() for p in key.split(".")]
        if not key.strip():
            raise ConfigError(f"--set {item!r}: empty key")
        if not all(parts):
            raise ConfigError(
                f"--set {item!r}: empty part in key {key.strip()!r} (expected names joined by "
                "single dots, e.g. model.max_data)"
            )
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


def read_toml(path: Path | str) -> dict[str, Any]:
    """The table in a TOML file; :class:`ConfigError` naming the file when it is missing, not a
    regular file, unreadable, not UTF-8 text or not valid TOML (a leading UTF-8 byte-order mark
    is allowed)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        raise ConfigError(f"{path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except ValueError as exc:  # e.g. an embedded NUL character
        raise ConfigError(f"{str(path)!r}: not a valid file name ({exc})") from exc
    if stat.S_ISDIR(mode):
        raise ConfigError(f"{path}: is a directory, not a TOML file")
    if not stat.S_ISREG(mode):
        raise ConfigError(f"{path}: not a regular file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
            "TOML files are UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def _looks_like_path(name: str) -> bool:
    """A ``safe-pilco run`` argument meant as a file: it ends with .toml or has a separator."""
    separators = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    return name.endswith(".toml") or any(sep in name for sep in separators)


def load_experiment(name_or_path: str, overrides: list[str] | None = None) -> dict[str, Any]:
    """A validated configuration from a built-in name or a TOML file, with overrides applied.

    A name that ends with ``.toml`` or contains a path separator is a file (:func:`read_toml`'s
    errors name it); any other name must be a built-in experiment.
    """
    if name_or_path in BUILTIN:
        config = _merge(DEFAULTS, BUILTIN[name_or_path])
    elif _looks_like_path(name_or_path):
        config = complete_config(read_toml(name_or_path))
    else:
        raise ConfigError(
            f"experiment {name_or_path!r}: not a built-in experiment "
            f"({', '.join(list_experiments())}) nor a .toml file"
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


def _lookup(config: dict[str, Any], key: str) -> Any:
    """The value at a dotted key path such as ``model.max_data``."""
    node: Any = config
    for part in key.split("."):
        node = node[part]
    return node


def _check_length(items: list[Any], key: str, limit: int = MAX_DIM) -> None:
    _check(len(items) <= limit, key, f"expected at most {limit} entries, got {len(items)}")


def _check_matrix_length(rows: list[Any], key: str) -> None:
    """A list of numbers or of rows: at most :data:`MAX_DIM` rows, each at most as long."""
    _check_length(rows, key)
    for i, row in enumerate(rows):
        if isinstance(row, list):
            _check_length(row, f"{key}[{i}]")


def _validate_data_size(config: dict[str, Any]) -> None:
    """Bound the data the run records and the GP is fitted to (not any one key's bound).

    The run records ``horizon × (random_rollouts + iterations)`` transitions (``subs`` repeats an
    action without recording more); with ``model.max_data = 0`` the GP is fitted to all of them,
    so its memory grows with every episode. The total is capped by :data:`MAX_TRANSITIONS`; the
    GP's data, ``min(model.max_data, total)`` or the total when ``model.max_data = 0``, by
    :data:`MAX_EXACT_DATA` for the exact GP and :data:`MAX_MODEL_DATA` for the sparse one
    (``"auto"`` is sparse above ``model.sparse_above <= MAX_EXACT_DATA``). A longer run with an
    unlimited GP is rejected with the fix named (set ``model.max_data``, or use the sparse GP),
    rather than accepted to run out of memory hours later.
    """
    horizon, random, iterations = (
        config["horizon"],
        config["random_rollouts"],
        config["iterations"],
    )
    total = horizon * (random + iterations)
    product = f"horizon × (random_rollouts + iterations) = {horizon} × ({random} + {iterations})"
    if total > MAX_TRANSITIONS:
        raise ConfigError(
            f"horizon × (random_rollouts + iterations): {horizon} × ({random} + {iterations}) = "
            f"{total} transitions, expected at most {MAX_TRANSITIONS} (every transition is kept "
            "in memory and in data.npz)"
        )
    model = config["model"]
    max_data = model["max_data"]
    n = min(max_data, total) if max_data else total
    exact = model["type"] == "exact"
    limit = MAX_EXACT_DATA if exact else MAX_MODEL_DATA
    if n > limit:
        kind = (
            "the exact GP (model.type = 'exact'), whose n × n kernel matrices grow as n²,"
            if exact
            else "the sparse GP"
        )
        other = " or use model.type = 'auto' or 'sparse'" if exact else ""
        allowed = "0 (no limit)" if not max_data else str(max_data)
        raise ConfigError(
            f"model.max_data: {kind} would be fitted to {n} transitions ({product} = {total}, "
            f"model.max_data = {allowed}), expected at most {limit}: set model.max_data to at "
            f"most {limit}{other}"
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
    for key, (low, high, note) in INT_BOUNDS.items():
        value = _lookup(config, key)
        _check(
            _is_int(value) and low <= value <= high,
            key,
            f"expected an integer in [{low}, {high}]{note}, got {value!r}",
        )
    _check(isinstance(config["normalize"], bool), "normalize", "expected true or false")
    _check(
        isinstance(config["angle_dims"], list)
        and all(_is_int(a) and a >= 0 for a in config["angle_dims"]),
        "angle_dims",
        "expected a list of state indices",
    )
    _check_length(config["angle_dims"], "angle_dims")
    _check(isinstance(config["env_kwargs"], dict), "env_kwargs", "expected a table")
    init = config["initial_state"]
    _check(_numbers(init["mean"]), "initial_state.mean", "expected a list of numbers")
    _check_length(init["mean"], "initial_state.mean")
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
        ctrl["squash"] in ("sin", "sat"),
        "controller.squash",
        f"expected 'sin' or 'sat', got {ctrl['squash']!r}",
    )
    _check(
        _numbers(ctrl["max_action"]) and all(a > 0 for a in ctrl["max_action"]),
        "controller.max_action",
        "expected a list of positive numbers (empty: the environment's action bounds)",
    )
    _check_length(ctrl["max_action"], "controller.max_action")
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
    _check_length(cost["target"], "cost.target")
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
    _check_matrix_length(w, "cost.weights")
    model = config["model"]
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
    safety = config["safety"]
    _check(isinstance(safety["enabled"], bool), "safety.enabled", "expected true or false")
    _check(
        isinstance(safety["constraints"], list),
        "safety.constraints",
        f"expected a list of constraint tables, got {safety['constraints']!r}",
    )
    _check_length(safety["constraints"], "safety.constraints", MAX_CONSTRAINTS)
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
        for field, item in spec.items():
            if isinstance(item, list):
                _check_length(item, f"{key}.{field}")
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
    _check(_number(succ["threshold"]), "success.threshold", "expected a finite number")
    _validate_data_size(config)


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
        p = spec["slack_penalty"]
        _check(isinstance(p, int | float) and p > 0, f"{table}.slack_penalty", "expected > 0")
    _check(isinstance(filt["explore"], bool), "filter.explore", "expected true or false")
    sw = mpc["state_weights"]
    _check(
        _numbers(sw) or (isinstance(sw, list) and all(_numbers(row) for row in sw)),
        "mpc.state_weights",
        "expected a list of numbers (diagonal) or a list of rows (empty: cost.weights)",
    )
    _check_matrix_length(sw, "mpc.state_weights")
    _check(
        _numbers(mpc["action_weights"]) and all(w > 0 for w in mpc["action_weights"]),
        "mpc.action_weights",
        "expected a list of positive numbers (empty: 0.01 per action)",
    )
    _check_length(mpc["action_weights"], "mpc.action_weights")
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
