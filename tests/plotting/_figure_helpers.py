"""Helpers of the figure tests (imported as ``_figure_helpers``; the test folders are not
packages): the settings of the small runs the figures are drawn from, and checks of a figure."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np

from safe_pilco.experiment.run_directory import read_metrics
from safe_pilco.plotting import FigureResult, save_figure

REPO = Path(__file__).resolve().parents[2]
SMALL = [
    "horizon=6",
    "random_rollouts=2",
    "iterations=2",
    "controller.num_basis=5",
    "policy.maxiter=5",
    "policy.initial_restarts=1",
    "model.restarts=1",
    "model.maxiter=30",
    "threads=1",
]


def copy_run(run: Path, tmp_path: Path, name: str | None = None) -> Path:
    """A copy of the run directory ``run`` in ``tmp_path`` (to damage without harm)."""
    dest = tmp_path / (name or run.name)
    shutil.copytree(run, dest)
    return dest


def by_gid(result: FigureResult, gid: str) -> Any:
    """The first artist of the figure with this ``gid``."""
    found = result.figure.findobj(lambda a: a.get_gid() == gid)
    assert found, f"no artist with gid {gid!r}"
    return found[0]


def assert_saved(result: FigureResult, out: Path, stem: str) -> None:
    """Save the figure as PNG and PDF; both are written, and the PNG is not blank."""
    paths = save_figure(result.figure, out, stem, formats=("png", "pdf"), dpi=40)
    assert [p.name for p in paths] == [f"{stem}.png", f"{stem}.pdf"]
    png, pdf = paths
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 1000
    image = mpimg.imread(png)[..., :3]
    assert image.var() > 1e-3, f"{png} looks blank"


def learned(run: Path) -> list[int]:
    """The learned episodes of a run (per ``metrics.csv``)."""
    return [int(r["episode"]) for r in read_metrics(run) if r["kind"] == "learned"]


def floats(rows: list[dict[str, str]], key: str) -> np.ndarray:
    """A ``metrics.csv`` column as floats (NaN where empty)."""
    return np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
