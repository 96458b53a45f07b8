"""The figures ``safe-pilco figures`` makes (:data:`FIGURES`) and :func:`make_figures`, which
draws each of them for every family of runs.

Runs are grouped by what differs between them (:func:`~safe_pilco.plotting.runs.group_runs`: a
sweep's grid cells, or the configuration keys in which runs differ); the groups on one
environment form a family, and each figure is drawn once per family with one curve, colour or
panel per group (never pooling groups). ``safety_performance`` needs a family with a group with
``safety.enabled = true`` and one with ``false`` (the sweep ``--grid safety.enabled=true,false``).
A figure that cannot be drawn is reported with the reason (its
:class:`~safe_pilco.errors.FigureDataError`) in :attr:`MakeReport.skipped`; the command's
arguments, output and exit status are in :mod:`safe_pilco.cli`.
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
from .runs import Run, RunGroup, group_runs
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


@dataclass
class MakeReport:
    """What :func:`make_figures` wrote (``paths``; ``made``: ``(figure, family)``), could not
    draw (``skipped``: ``(figure, family, reason)``) and the groups it drew (``groups``:
    family -> labels)."""

    paths: list[Path] = field(default_factory=list)
    made: list[tuple[str, str]] = field(default_factory=list)
    skipped: list[tuple[str, str, str]] = field(default_factory=list)
    groups: dict[str, list[str]] = field(default_factory=dict)


def families(groups: Sequence[RunGroup]) -> dict[str, list[RunGroup]]:
    """The groups by family (the file-name stem of their figures), in order."""
    out: dict[str, list[RunGroup]] = {}
    for group in groups:
        out.setdefault(group.family, []).append(group)
    return out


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
    """Every figure (or those in ``only``) for every family of the runs, written to ``out_dir``
    as ``FAMILY_FIGURE.FORMAT``.

    Runs are grouped by :func:`~safe_pilco.plotting.runs.group_runs`; per family: learning
    curves, calibration and rejections over all seeds of each group, the long-term prediction
    (``episode``: a learned-episode number, default each run's last learned one), trajectories
    and the model check of each group's first seed, and Safe-PILCO against PILCO. What cannot
    be drawn is in the report's ``skipped``, with the reason given to ``say``
    (``cannot draw FIGURE of FAMILY: REASON``); run directories without ``config.toml`` or
    ``metrics.csv`` are left out, said as ``skipping run DIR: ...``.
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
    makers: dict[str, Callable[[list[RunGroup]], FigureResult]] = {
        "learning_curves": learning_curves,
        "prediction": functools.partial(long_term_prediction, episode=episode),
        "trajectories": functools.partial(trajectories, episode=episode),
        "calibration": risk_calibration,
        "rejections": rejections,
        "model_check": model_check,
        "safety_performance": safety_performance,
    }
    for family, groups in families(group_runs(usable)).items():
        report.groups[family] = [g.label for g in groups]
        say(
            f"{family}: {len(groups)} group(s): "
            + "; ".join(f"{g.label} ({g.seeds_text})" for g in groups)
        )
        for figure_name in FIGURES:
            if figure_name not in wanted:
                continue
            try:
                result = makers[figure_name](groups)
            except FigureDataError as exc:
                reason = str(exc).splitlines()[0]
                report.skipped.append((figure_name, family, reason))
                say(f"cannot draw {figure_name} of {family}: {reason}")
                continue
            paths = save_figure(
                result.figure, out_dir, f"{family}_{figure_name}", formats=formats, dpi=dpi
            )
            report.paths.extend(paths)
            report.made.append((figure_name, family))
            for p in paths:
                say(f"wrote {p}")
    if not usable:
        for w in wanted:
            report.skipped.append((w, "", "no usable run directory"))
            say(f"cannot draw {w}: no usable run directory (with config.toml and metrics.csv)")
    return report
