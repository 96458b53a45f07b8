"""Reading run directories for figures: a cached, read-only :class:`Run` and finding runs.

:class:`Run` reads through the run-directory code of :mod:`safe_pilco.experiment.run_directory`
(:class:`~safe_pilco.experiment.run_directory.RunDirectory` for the layout and the saved
configuration, :func:`~safe_pilco.experiment.run_directory.read_metrics`,
:func:`~safe_pilco.experiment.run_directory.load_npz`); what it adds is what figures need: every
file is read once and cached, a missing file or key raises
:class:`~safe_pilco.errors.FigureDataError` naming it, and partial runs (interrupted, or still
running) are read as far as they go. Nothing here writes to a run directory.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FigureDataError
from ..experiment.config import ExperimentConfig
from ..experiment.run_directory import RunDirectory, load_npz, read_metrics


def _float(text: str | None) -> float:
    """A ``metrics.csv`` cell as a float (NaN where empty)."""
    return math.nan if text is None or text == "" else float(text)


class Run:
    """Read-only view of one run directory; files are read on first use and cached."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.directory = RunDirectory(self.root)
        self._cache: dict[str, Any] = {}

    def __repr__(self) -> str:
        return f"Run({str(self.root)!r})"

    def require(self, relative: str) -> Path:
        """The path of ``relative`` in the run; :class:`FigureDataError` if it does not exist."""
        path = self.root / relative
        if not path.exists():
            raise FigureDataError(
                f"{self.root}: missing {relative}", run_dir=self.root, missing=relative
            )
        return path

    @property
    def experiment(self) -> ExperimentConfig:
        """The run's validated configuration: ``config.toml`` with the defaults of every key
        filled in."""
        if "experiment" not in self._cache:
            self.require("config.toml")
            self._cache["experiment"] = self.directory.read_config()
        return self._cache["experiment"]

    @property
    def config(self) -> dict[str, Any]:
        """:attr:`experiment` as nested dicts (its TOML tables), for code that reads tables."""
        if "config" not in self._cache:
            self._cache["config"] = self.experiment.to_dict()
        return self._cache["config"]

    @property
    def name(self) -> str:
        """The configuration's ``name`` (runs of one experiment share it)."""
        return self.experiment.name

    @property
    def seed(self) -> int:
        """The configuration's ``seed``."""
        return self.experiment.seed

    @property
    def label(self) -> str:
        """``NAME seed SEED``, for titles."""
        return f"{self.name} seed {self.seed}"

    @property
    def rows(self) -> list[dict[str, str]]:
        """The rows of ``metrics.csv`` (strings; empty where not applicable)."""
        if "rows" not in self._cache:
            self.require("metrics.csv")
            self._cache["rows"] = read_metrics(self.root)
        return self._cache["rows"]

    def column(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """``(episodes, values)`` of a ``metrics.csv`` column as floats (NaN where empty)."""
        rows = self.rows
        if rows and key not in rows[0]:
            raise FigureDataError(
                f"{self.root}: metrics.csv has no column {key!r}",
                run_dir=self.root,
                missing=f"metrics.csv:{key}",
            )
        episodes = np.array([int(r["episode"]) for r in rows], dtype=int)
        return episodes, np.array([_float(r.get(key)) for r in rows])

    def kinds(self) -> dict[int, str]:
        """Episode -> its kind in ``metrics.csv`` (``random``, ``learned``, ``rejected``, ...)."""
        return {int(r["episode"]): r["kind"] for r in self.rows}

    def learned_episodes(self) -> list[int]:
        """Learned episodes (per ``metrics.csv``) whose episode file exists."""
        return [
            e
            for e, kind in self.kinds().items()
            if kind == "learned" and self.directory.episode_path(e).exists()
        ]

    def episode(self, index: int, keys: Sequence[str] = ()) -> dict[str, np.ndarray]:
        """The arrays of ``episodes/NNN.npz``; :class:`FigureDataError` if a key is missing."""
        relative = self.directory.episode_path(index).relative_to(self.root).as_posix()
        cache_key = f"episode:{index}"
        if cache_key not in self._cache:
            self._cache[cache_key] = load_npz(self.require(relative))
        arrays = self._cache[cache_key]
        for key in keys:
            if key not in arrays:
                raise FigureDataError(
                    f"{self.root}: {relative} has no {key!r}",
                    run_dir=self.root,
                    missing=f"{relative}:{key}",
                )
        return arrays

    @property
    def decisions(self) -> list[dict[str, Any]]:
        """The Safe-PILCO decisions of ``decisions.jsonl`` (one per learned iteration)."""
        if "decisions" not in self._cache:
            text = self.require("decisions.jsonl").read_text()
            self._cache["decisions"] = [json.loads(x) for x in text.splitlines() if x.strip()]
        return self._cache["decisions"]


#: What the figure functions accept as a run: a :class:`Run` or the path of a run directory.
RunLike = Run | Path | str


def as_run(run: RunLike) -> Run:
    """``run`` as a :class:`Run`."""
    return run if isinstance(run, Run) else Run(run)


def as_runs(runs: RunLike | Sequence[RunLike]) -> list[Run]:
    """One run or several as a non-empty list of :class:`Run` (:class:`ValueError` if empty)."""
    if isinstance(runs, Run | Path | str):
        return [as_run(runs)]
    out = [as_run(r) for r in runs]
    if not out:
        raise ValueError("runs: expected at least one run directory")
    return out


def stack_by_episode(runs: Sequence[Run], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(episodes (E,), values (S, E))`` of a metrics column, NaN where a run lacks it."""
    columns = [r.column(key) for r in runs]
    n = max((int(e.max()) + 1 for e, _ in columns if e.size), default=0)
    values = np.full((len(runs), n), np.nan)
    for s, (episodes, column) in enumerate(columns):
        values[s, episodes] = column
    return np.arange(n), values


def default_episode(run: Run, key: str) -> int:
    """The last learned episode whose file has ``key`` (:class:`FigureDataError` if none has)."""
    for e in reversed(run.learned_episodes()):
        if key in run.episode(e):
            return e
    raise FigureDataError(
        f"{run.root}: no learned episode in episodes/ has {key!r} (metrics.csv lists "
        f"{sum(k == 'learned' for k in run.kinds().values())} learned episodes)",
        run_dir=run.root,
        missing=f"episodes/NNN.npz:{key}",
    )


def run_names(runs: Sequence[Run]) -> list[str]:
    """``seed N`` per run, or the directory names where seeds repeat."""
    seeds = [r.seed for r in runs]
    if len(set(seeds)) == len(seeds):
        return [f"seed {s}" for s in seeds]
    return [r.root.name for r in runs]


def find_runs(paths: Sequence[Path | str]) -> list[Path]:
    """Run directories among ``paths``: each path that has a ``config.toml``, or else its
    subdirectories that have one (a folder of runs)."""
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.toml").is_file():
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(c for c in p.iterdir() if (c / "config.toml").is_file()))
    return found


def group_runs(run_dirs: Sequence[Path | str]) -> dict[str, list[Run]]:
    """Runs grouped by their configuration's ``name``, each group sorted by seed."""
    groups: dict[str, list[Run]] = {}
    for d in run_dirs:
        run = Run(d)
        groups.setdefault(run.name, []).append(run)
    return {k: sorted(v, key=lambda r: (r.seed, str(r.root))) for k, v in groups.items()}
