"""Where each member of a sweep stands, read from its run directory, and the index ``sweep.csv``.

A member is *done* when its checkpoint holds all its episodes (:func:`episodes_done` against
:func:`total_episodes`); its summary metrics come from its own ``metrics.csv``
(:func:`run_metrics`). The driver keeps one row per member in ``DIR/sweep.csv``
(:func:`index_csv`, :func:`read_index`): id, grid values, seed, status, attempts, error and the
:data:`METRIC_COLUMNS`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..experiment.config import ExperimentConfig
from ..experiment.run_directory import read_metrics

#: The index of the members in the sweep folder (one row per member).
INDEX_FILE = "sweep.csv"
#: The folder of the members' log files (``logs/ID.log``) in the sweep folder.
LOG_DIR = "logs"
#: The values of the ``status`` column of ``sweep.csv``.
STATUSES = ("done", "failed", "pending", "running")

#: Summary metrics of one member (columns of ``sweep.csv`` after the parameters).
METRIC_COLUMNS = [
    "episodes",
    "learned_episodes",
    "rejected_iterations",
    "violations",
    "violation_episodes",
    "final_return",
    "final_cost",
    "first_success",
    "successes",
    "wall_seconds",
]
#: The columns of ``sweep.csv`` after ``member``, the grid keys and ``seed``.
INDEX_TAIL = ["status", "attempts", "error", *METRIC_COLUMNS]


def episodes_done(run_dir: Path) -> int:
    """Episodes (iterations) in the run's checkpoint; 0 without one."""
    state = run_dir / "checkpoint" / "state.json"
    try:
        return int(json.loads(state.read_text())["iterations_done"])
    except (FileNotFoundError, KeyError, ValueError, TypeError):
        return 0


def total_episodes(config: ExperimentConfig) -> int:
    """Episodes a run of ``config`` has when it is finished (random rollouts + iterations)."""
    return config.random_rollouts + config.iterations


def as_float(text: Any) -> float:
    """``float(text)``, or NaN where it is not a number (an empty CSV cell)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def as_int(text: Any) -> int:
    """``int(text)`` of a number, or 0 where it is not a finite number."""
    value = as_float(text)
    return int(value) if math.isfinite(value) else 0


def run_metrics(run_dir: Path) -> dict[str, Any]:
    """Summary metrics of one run directory from its ``metrics.csv``.

    ``violations``: violating steps summed over the learned episodes; ``violation_episodes``:
    learned episodes with at least one; ``final_return`` / ``final_cost``: realised return /
    cost of the last learned episode; ``first_success``: the learning iteration (1 = the first
    after the random rollouts, rejected iterations counted) of the first successful learned
    episode, ``inf`` if none succeeded; ``successes``: successful learned episodes.
    """
    try:
        rows = read_metrics(run_dir)
    except FileNotFoundError:
        return {}
    learned = [r for r in rows if r["kind"] == "learned"]
    n_random = sum(r["kind"] == "random" for r in rows)
    successes = [int(r["episode"]) for r in learned if as_float(r["success"]) == 1]
    out: dict[str, Any] = {
        "episodes": len(rows),
        "learned_episodes": len(learned),
        "rejected_iterations": sum(r["kind"] == "rejected" for r in rows),
        "violations": int(sum(as_float(r["violations"]) for r in learned)),
        "violation_episodes": sum(as_float(r["violations"]) > 0 for r in learned),
        "successes": len(successes),
        "first_success": (successes[0] - n_random + 1) if successes else math.inf,
    }
    if learned:
        out["final_return"] = as_float(learned[-1]["realised_return"])
        out["final_cost"] = as_float(learned[-1]["realised_cost"])
    return out


def index_csv(rows: list[dict[str, Any]], grid_keys: Sequence[str]) -> str:
    """The text of ``sweep.csv`` for the members' ``rows`` (columns of other names are left out)."""
    buffer = io.StringIO()
    fields = ["member", *grid_keys, "seed", *INDEX_TAIL]
    writer = csv.DictWriter(buffer, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buffer.getvalue()


def read_index(root: Path | str) -> list[dict[str, str]]:
    """The rows of ``DIR/sweep.csv`` (strings); empty if there is none."""
    path = Path(root) / INDEX_FILE
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
