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
from ..experiment.run_directory import learned_episode, read_metrics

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
    """Episodes (iterations) in the run's checkpoint; 0 without one.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     before = episodes_done(Path(d))  # no checkpoint
        ...     (Path(d) / "checkpoint").mkdir()
        ...     _ = (Path(d) / "checkpoint" / "state.json").write_text('{"iterations_done": 4}')
        ...     before, episodes_done(Path(d))
        (0, 4)
    """
    state = run_dir / "checkpoint" / "state.json"
    try:
        return int(json.loads(state.read_text())["iterations_done"])
    except (FileNotFoundError, KeyError, ValueError, TypeError):
        return 0


def total_episodes(config: ExperimentConfig) -> int:
    """Episodes a run of ``config`` has when it is finished (random rollouts + iterations).

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> total_episodes(load_experiment("linear-cars", ["random_rollouts=2", "iterations=3"]))
        5
    """
    return config.random_rollouts + config.iterations


def as_float(text: Any) -> float:
    """``float(text)``, or NaN where it is not a number (an empty CSV cell).

    Example:
        >>> as_float("2.5"), as_float("")
        (2.5, nan)
    """
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def as_int(text: Any) -> int:
    """``int(text)`` of a number, or 0 where it is not a finite number.

    Example:
        >>> as_int("3.0"), as_int(""), as_int("inf")
        (3, 0, 0)
    """
    value = as_float(text)
    return int(value) if math.isfinite(value) else 0


def run_metrics(run_dir: Path) -> dict[str, Any]:
    """Summary metrics of one run directory from its ``metrics.csv``.

    ``violations``: violating steps summed over the learned episodes; ``violation_episodes``:
    learned episodes with at least one; ``final_return`` / ``final_cost``: realised return /
    cost of the last learned episode; ``first_success``: the learned-episode number
    (:func:`~safe_pilco.experiment.run_directory.learned_episode`: 1 = the first after the random
    rollouts, rejected iterations counted) of the first successful learned episode, ``inf`` if
    none succeeded; ``successes``: successful learned episodes.

    Example:
        >>> import tempfile
        >>> from safe_pilco.experiment.run_directory import metrics_csv
        >>> rows = [{"episode": 0, "kind": "random", "violations": 2, "success": 0},
        ...         {"episode": 1, "kind": "learned", "violations": 1, "success": 0,
        ...          "realised_return": -3.0, "realised_cost": 3.0},
        ...         {"episode": 2, "kind": "learned", "violations": 0, "success": 1,
        ...          "realised_return": -1.0, "realised_cost": 1.0}]
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = (Path(d) / "metrics.csv").write_text(metrics_csv(rows))
        ...     m = run_metrics(Path(d))
        >>> m["episodes"], m["learned_episodes"], m["violations"], m["successes"], m["first_success"]
        (3, 2, 1, 1, 2)
        >>> m["final_return"], run_metrics(Path("no-such-run"))
        (-1.0, {})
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
        "first_success": learned_episode(successes[0], n_random) if successes else math.inf,
    }
    if learned:
        out["final_return"] = as_float(learned[-1]["realised_return"])
        out["final_cost"] = as_float(learned[-1]["realised_cost"])
    return out


def index_csv(rows: list[dict[str, Any]], grid_keys: Sequence[str]) -> str:
    """The text of ``sweep.csv`` for the members' ``rows`` (columns of other names are left out).

    Example:
        >>> text = index_csv([{"member": "seed0", "seed": 0, "status": "done", "extra": 1}], [])
        >>> text.splitlines()[0].split(",")[:4], text.splitlines()[1][:16]
        (['member', 'seed', 'status', 'attempts'], 'seed0,0,done,,,,')
    """
    buffer = io.StringIO()
    fields = ["member", *grid_keys, "seed", *INDEX_TAIL]
    writer = csv.DictWriter(buffer, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buffer.getvalue()


def read_index(root: Path | str) -> list[dict[str, str]]:
    """The rows of ``DIR/sweep.csv`` (strings); empty if there is none.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     empty = read_index(d)
        ...     _ = (Path(d) / INDEX_FILE).write_text(index_csv([{"member": "seed0", "seed": 0}], []))
        ...     empty, read_index(d)[0]["member"]
        ([], 'seed0')
    """
    path = Path(root) / INDEX_FILE
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
