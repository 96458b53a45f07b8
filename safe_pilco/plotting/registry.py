"""The figures ``safe-pilco figures`` makes (:data:`FIGURES`) and :func:`make_figures`, which
makes every figure a set of runs supports.

Runs are grouped by their configuration's name (:func:`~safe_pilco.plotting.runs.group_runs`);
each group gets the figures over its seeds and those of its first seed, and each pair of groups on
the same environment and constraints with safety on and off gets Safe-PILCO against PILCO. A
figure whose inputs are absent is skipped with the reason (its
:class:`~safe_pilco.errors.FigureDataError`). The command's arguments and output are in
:mod:`safe_pilco.cli`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import FigureDataError
from .figures.calibration import risk_calibration
from .figures.learning_curves import learning_curves
from .figures.model_check import model_check
from .figures.prediction import long_term_prediction
from .figures.rejections import rejections
from .figures.safety_performance import safety_performance
from .figures.trajectories import trajectories
from .runs import Run, group_runs
from .style import FigureResult, save_figure

#: The figure names accepted by ``--only``, in the order they are made.
FIGURES = (
    "learning_curves",
    "prediction",
    "trajectories",
    "calibration",
    "rejections",
    "model_check",
    "safety_performance",
)


def _pairs(groups: dict[str, list[Run]]) -> list[tuple[str, str]]:
    """(safe, unsafe) group names: same environment and constraints, safety on and off."""
    out = []
    for a, ra in groups.items():
        for b, rb in groups.items():
            ca, cb = ra[0].config, rb[0].config
            if (
                ca["safety"]["enabled"]
                and not cb["safety"]["enabled"]
                and ca["env"] == cb["env"]
                and ca["safety"]["constraints"] == cb["safety"]["constraints"]
            ):
                out.append((a, b))
    return out


@dataclass
class MakeReport:
    """What :func:`make_figures` wrote (``paths``; ``made``: ``(figure, group)``) and skipped
    (``(figure, group, reason)``)."""

    paths: list[Path] = field(default_factory=list)
    made: list[tuple[str, str]] = field(default_factory=list)
    skipped: list[tuple[str, str, str]] = field(default_factory=list)


def make_figures(
    run_dirs: Sequence[Path | str],
    out_dir: Path | str,
    *,
    only: Sequence[str] | None = None,
    formats: Sequence[str] = ("png", "pdf"),
    dpi: int = 150,
    episode: int | None = None,
    say: Callable[[str], None] = print,
) -> MakeReport:
    """Every figure the runs support, written to ``out_dir`` as ``GROUP_FIGURE.FORMAT``.

    Runs are grouped by configuration name; per group: learning curves, calibration and
    rejections over all its seeds, the long-term prediction (``episode``, default the last
    learned one), trajectories and the model check of its first seed. Safe-PILCO against PILCO is
    made for each pair of groups on the same environment and constraints with safety on and off.
    A figure whose inputs are absent is skipped, with the reason given to ``say``.
    """
    wanted = list(FIGURES) if not only else list(only)
    unknown = [w for w in wanted if w not in FIGURES]
    if unknown:
        raise ValueError(f"only: unknown figure(s) {unknown}; known: {', '.join(FIGURES)}")
    report = MakeReport()
    usable = []
    for d in run_dirs:
        try:
            Run(d).require("config.toml")
            Run(d).require("metrics.csv")
        except FigureDataError as exc:
            say(f"skipping run {d}: {exc}")
            continue
        usable.append(d)
    groups = group_runs(usable)
    plans: list[tuple[str, str, Callable[[], FigureResult]]] = []
    for name, runs in groups.items():
        first = runs[0]
        plans += [
            ("learning_curves", name, functools.partial(learning_curves, runs)),
            ("prediction", name, functools.partial(long_term_prediction, first, episode)),
            ("trajectories", name, functools.partial(trajectories, first, episode=episode)),
            ("calibration", name, functools.partial(risk_calibration, runs)),
            ("rejections", name, functools.partial(rejections, runs)),
            ("model_check", name, functools.partial(model_check, first)),
        ]
    for safe, unsafe in _pairs(groups):
        plans.append(
            (
                "safety_performance",
                f"{safe}_vs_{unsafe}",
                functools.partial(safety_performance, groups[safe], groups[unsafe]),
            )
        )
    plans.sort(key=lambda p: FIGURES.index(p[0]))
    for figure_name, group, make in plans:
        if figure_name not in wanted:
            continue
        try:
            result = make()
        except FigureDataError as exc:
            report.skipped.append((figure_name, group, str(exc)))
            say(f"skipped {figure_name} of {group}: {exc}")
            continue
        paths = save_figure(
            result.figure, out_dir, f"{group}_{figure_name}", formats=formats, dpi=dpi
        )
        report.paths.extend(paths)
        report.made.append((figure_name, group))
        for p in paths:
            say(f"wrote {p}")
    for w in wanted:
        if not any(p[0] == w for p in plans):
            reason = (
                "needs a safe and an unsafe group on the same environment and constraints"
                if w == "safety_performance"
                else "no runs"
            )
            report.skipped.append((w, "", reason))
            say(f"skipped {w}: {reason}")
    return report
