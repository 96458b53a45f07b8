"""Reading run directories for figures: a cached, read-only :class:`Run` and finding runs.

:class:`Run` reads through the run-directory code of :mod:`safe_pilco.experiment.run_directory`
(:class:`~safe_pilco.experiment.run_directory.RunDirectory` for the layout and the saved
configuration, :func:`~safe_pilco.experiment.run_directory.read_metrics`,
:func:`~safe_pilco.experiment.run_directory.load_npz`); what it adds is what figures need: every
file is read once and cached, a missing file or key raises
:class:`~safe_pilco.errors.FigureDataError` naming it, and partial runs (interrupted, or still
running) are read as far as they go. Nothing here writes to a run directory.

Figures compare *groups* of runs (:class:`RunGroup`, made by :func:`group_runs`): the seeds of
one setting are pooled, different settings never are. Members of one sweep are grouped by their
grid values (``safety.enabled=true``), other runs by the configuration keys in which they differ
(their experiment ``name`` first, with the method -- Safe-PILCO, PILCO, ... -- when it differs).
Episodes are numbered as people count them, in learned episodes
(:func:`~safe_pilco.experiment.run_directory.learned_episode`: 1 is the first after the random
rollouts), never by the ``metrics.csv`` index.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FigureDataError
from ..experiment.config import ExperimentConfig
from ..experiment.run_directory import RunDirectory, learned_episode, load_npz, read_metrics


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
    def random_rollouts(self) -> int:
        """The configuration's ``random_rollouts`` (the episodes before the first learned one)."""
        return self.experiment.random_rollouts

    def learned_number(self, episode: int) -> int:
        """The learned-episode number (1 = the first after the random rollouts) of the
        ``metrics.csv`` episode index ``episode``."""
        return int(learned_episode(int(episode), self.random_rollouts))

    def episode_index(self, number: int) -> int:
        """The ``metrics.csv`` episode index of learned episode ``number`` (the inverse of
        :meth:`learned_number`)."""
        return int(number) + self.random_rollouts - 1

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
    """``(numbers (E,), values (S, E))`` of a metrics column over the runs, NaN where a run lacks
    an episode; ``numbers`` are learned-episode numbers (``1 − R, ..., 0`` the ``R`` random
    rollouts, then ``1, 2, ...``). The runs must share ``random_rollouts`` (one group does)."""
    rollouts = {r.random_rollouts for r in runs}
    if len(rollouts) > 1:
        raise ValueError(
            f"runs: expected one random_rollouts over the runs stacked, got {sorted(rollouts)}"
        )
    columns = [r.column(key) for r in runs]
    n = max((int(e.max()) + 1 for e, _ in columns if e.size), default=0)
    values = np.full((len(runs), n), np.nan)
    for s, (episodes, column) in enumerate(columns):
        values[s, episodes] = column
    return learned_episode(np.arange(n), rollouts.pop() if rollouts else 0), values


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
    subdirectories that have one (a folder of runs, a sweep folder)."""
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.toml").is_file():
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(c for c in p.iterdir() if (c / "config.toml").is_file()))
    return found


# ------------------------------------------------------------------------------------ groups
def method_name(config: ExperimentConfig) -> str:
    """The method a configuration runs: ``GP-MPC``, ``Safe-PILCO`` or ``PILCO`` (``+ filter``
    with the run-time safety filter).

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> method_name(load_experiment("linear-cars")), method_name(load_experiment("mountain-car"))
        ('Safe-PILCO', 'PILCO')
    """
    base = "GP-MPC" if config.mpc.enabled else "Safe-PILCO" if config.safety.enabled else "PILCO"
    return f"{base} + filter" if config.filter.enabled else base


@dataclass
class RunGroup:
    """Runs of one setting over seeds, drawn as one curve (or panel) and named by ``label``.

    ``label``: the legend text, what distinguishes the group from the others it is drawn with
    (``safety.enabled=true``, ``linear-cars (Safe-PILCO)``, or the experiment name when there is
    one group). ``params``: ``(key, value text)`` that define it (a sweep's grid values, or the
    configuration keys that differ). ``family``: the file-name stem of the figures it is drawn in
    (runs on one environment are drawn together). ``runs``: sorted by seed.
    """

    label: str
    runs: list[Run]
    params: tuple[tuple[str, str], ...] = ()
    family: str = ""

    def __post_init__(self) -> None:
        if not self.runs:
            raise ValueError(f"runs: group {self.label!r} expected at least one run")
        self.family = self.family or self.runs[0].name

    @property
    def first(self) -> Run:
        """The run of the lowest seed (the one single-run figures draw)."""
        return self.runs[0]

    @property
    def experiment(self) -> ExperimentConfig:
        """The configuration of the first run (the group's runs differ only in their seed)."""
        return self.first.experiment

    @property
    def method(self) -> str:
        """:func:`method_name` of the group's configuration."""
        return method_name(self.experiment)

    @property
    def seeds_text(self) -> str:
        """``1 seed`` / ``N seeds``."""
        n = len(self.runs)
        return f"{n} seed{'s' if n != 1 else ''}"

    def describe(self, run: Run | None = None) -> str:
        """``LABEL, seed S`` of ``run`` (default: the first run), for a single-run title."""
        run = run or self.first
        return f"{self.label}, seed {run.seed}"


#: What figure functions accept as groups: runs (grouped by :func:`group_runs`), a mapping
#: ``label -> runs``, or :class:`RunGroup` objects.
GroupsLike = RunLike | RunGroup | Sequence[RunLike] | Sequence[RunGroup] | Mapping[str, Any]


def as_groups(groups: GroupsLike) -> list[RunGroup]:
    """``groups`` as a non-empty list of :class:`RunGroup`: runs are grouped by
    :func:`group_runs`, a mapping's keys are the labels of its values' runs."""
    if isinstance(groups, RunGroup):
        return [groups]
    if isinstance(groups, Mapping):
        out = [
            RunGroup(str(label), sorted(as_runs(runs), key=_seed_order))
            for label, runs in groups.items()
        ]
    elif not isinstance(groups, Run | Path | str) and all(isinstance(g, RunGroup) for g in groups):
        out = list(groups)  # type: ignore[arg-type]
    else:
        out = group_runs(as_runs(groups))  # type: ignore[arg-type]
    if not out:
        raise ValueError("groups: expected at least one group of runs")
    return out


def _seed_order(run: Run) -> tuple[int, str]:
    return (run.seed, str(run.root))


def value_text(value: Any) -> str:
    """A configuration value as it is written on the command line (``true``, ``0.05``,
    ``[1.0, 2.0]``).

    Example:
        >>> value_text(True), value_text(0.05), value_text([1, 2])
        ('true', '0.05', '[1, 2]')
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str):
        return value
    return json.dumps(value, separators=(", ", ": "))


def _flat(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A configuration as ``{"table.key": value}`` (lists, and dicts inside lists, are values)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


#: Keys that never define a group (a seed is pooled; threads change nothing drawn).
_POOLED = {"seed", "threads"}


def _sweep_params(
    run: Run, specs: dict[Path, Any]
) -> tuple[Path, tuple[tuple[str, str], ...]] | None:
    """``(sweep folder, grid values)`` of a run that is a member of a sweep, else None."""
    from ..sweep.spec import SPEC_FILE, SweepSpec

    folder = run.root.parent.resolve()
    if folder not in specs:
        specs[folder] = None
        path = folder / SPEC_FILE
        if path.is_file():
            try:
                spec = SweepSpec.from_json(json.loads(path.read_text()))
                specs[folder] = {m.id: m for m in spec.members()}
            except (ValueError, KeyError, TypeError):
                specs[folder] = None  # not a readable spec: the run is grouped as any other
    members = specs[folder]
    member = None if members is None else members.get(run.root.name)
    if member is None or member.seed != run.seed:
        return None
    return folder, tuple(member.params)


def _family(runs: Sequence[Run]) -> str:
    names = list(dict.fromkeys(r.name for r in runs))
    return "_vs_".join(names)


def _sweep_groups(
    runs: list[Run], where: dict[Run, tuple[Path, tuple]], specs: dict[Path, Any]
) -> list[RunGroup]:
    """The grid cells of sweep members, in the sweep's own order (the grid as given)."""
    order = {
        (f, mid): i for f, members in specs.items() if members for i, mid in enumerate(members)
    }
    runs = sorted(runs, key=lambda r: (where[r][0].name, order[(where[r][0], r.root.name)]))
    folders = list(dict.fromkeys(where[r][0] for r in runs))
    cells: dict[tuple, list[Run]] = {}
    for run in runs:
        cells.setdefault(where[run], []).append(run)
    family = _family(runs)
    groups = []
    for (folder, params), members in cells.items():
        label = ", ".join(f"{k}={v}" for k, v in params) or members[0].name
        if len(folders) > 1:
            label = f"{folder.name}: {label}"
        groups.append(RunGroup(label, sorted(members, key=_seed_order), params, family))
    return groups


def _config_groups(runs: list[Run]) -> list[RunGroup]:
    flat = {r: {k: v for k, v in _flat(r.config).items() if k not in _POOLED} for r in runs}
    keys = list(dict.fromkeys(k for r in runs for k in flat[r]))
    text = {r: {k: value_text(flat[r].get(k, "(unset)")) for k in keys} for r in runs}
    differ = [k for k in keys if len({text[r][k] for r in runs}) > 1]
    cells: dict[tuple[str, ...], list[Run]] = {}
    for run in runs:
        cells.setdefault(tuple(text[run][k] for k in differ), []).append(run)
    names_differ = "name" in differ
    if names_differ:  # keys a name does not fix are named; the others are implied by the name
        shown = [
            k
            for k in differ
            if k != "name"
            and any(
                len({text[r][k] for r in runs if r.name == name}) > 1
                for name in {r.name for r in runs}
            )
        ]
    else:
        shown = differ
    methods = {method_name(r.experiment) for r in runs}
    family = _family(runs)
    groups = []
    for values, members in sorted(cells.items()):
        cell = dict(zip(differ, values, strict=True))
        parts = [f"{k}={cell[k]}" for k in shown]
        if names_differ:
            name = members[0].name
            method = f" ({method_name(members[0].experiment)})" if len(methods) > 1 else ""
            label = f"{name}{method}" + (f": {', '.join(parts)}" if parts else "")
        else:
            label = ", ".join(parts) or members[0].name
        params = tuple((k, cell[k]) for k in differ)
        groups.append(RunGroup(label, sorted(members, key=_seed_order), params, family))
    return groups


def group_runs(run_dirs: Sequence[RunLike]) -> list[RunGroup]:
    """The runs grouped by what differs between them, per environment.

    Runs on one environment form a *family* (drawn in the same figures; ``family``: their
    experiment names joined by ``_vs_``). Within it: when every run is a member of a sweep
    (its folder's ``sweep.json`` lists it), the groups are the sweep's grid cells and their
    labels the grid values (``safety.enabled=true``; the sweep folder's name first when there
    are several sweeps); otherwise runs are grouped by every configuration key but ``seed`` and
    ``threads``, and labelled by the keys that differ (the experiment name, with the method when
    methods differ, and the keys the name does not fix). One group alone is labelled by its
    experiment name. Seeds are pooled within a group, never across groups.

    Example:
        >>> group_runs([])
        []
    """
    runs = [as_run(d) for d in run_dirs]
    specs: dict[Path, Any] = {}
    by_env: dict[str, list[Run]] = {}
    for run in runs:
        by_env.setdefault(run.experiment.env, []).append(run)
    out: list[RunGroup] = []
    for members in by_env.values():
        members = sorted(members, key=lambda r: (r.name, r.seed, str(r.root)))
        where = {r: _sweep_params(r, specs) for r in members}
        if all(w is not None for w in where.values()):
            out += _sweep_groups(members, where, specs)  # type: ignore[arg-type]
        else:
            out += _config_groups(members)
    return out
