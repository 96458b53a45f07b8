"""Summaries over seeds: quantiles with never-succeeded seeds, ``summary.csv`` and its figure."""

from __future__ import annotations

import math
import runpy
import shutil
from pathlib import Path

import numpy as np
import pytest
from _sweep_helpers import REPO, csv_rows, fake_sweep

from safe_pilco.sweep import quantile, summarize


def test_quantile_matches_numpy_on_finite_values() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4, 7, 10):
        xs = rng.normal(size=n)
        for q in (0.0, 0.25, 0.5, 0.75, 1.0):
            assert quantile(list(xs), q) == pytest.approx(float(np.quantile(xs, q)), abs=1e-12)


def test_quantile_treats_never_as_the_largest_value() -> None:
    inf = math.inf
    assert quantile([1.0, 2.0, inf], 0.5) == 2.0
    assert quantile([1.0, 2.0, inf], 0.75) == inf  # between 2 and never: never
    assert quantile([1.0, 3.0, inf, inf], 0.25) == pytest.approx(2.5)
    assert quantile([inf, inf], 0.5) == inf
    assert math.isnan(quantile([], 0.5))
    with pytest.raises(ValueError, match="q"):
        quantile([1.0], 1.5)


def test_summarize_gives_median_and_iqr_per_cell(tmp_path: Path) -> None:
    root, truth = fake_sweep(tmp_path)
    entries = summarize(root)
    assert [e["safety.threshold"] for e in entries] == ["0.05", "0.1"]
    saved = csv_rows(root / "summary.csv")
    assert len(saved) == 2
    for entry, row in zip(entries, saved, strict=True):
        t = truth[entry["safety.threshold"]]
        assert entry["members"] == 4 and entry["done"] == len(t["violations"])
        for key in ("violations", "final_return"):
            assert entry[f"{key}_median"] == pytest.approx(np.median(t[key]))
            assert entry[f"{key}_q25"] == pytest.approx(np.percentile(t[key], 25))
            assert entry[f"{key}_q75"] == pytest.approx(np.percentile(t[key], 75))
            assert float(row[f"{key}_median"]) == pytest.approx(np.median(t[key]), rel=1e-5)
        # first successes: 0.05 -> (inf, 2, 2, 2), 0.1 -> (inf, 2, 2) (seed 3 unfinished);
        # sorted, the median is 2 in both, and the upper quartile lies between 2 and inf
        assert entry["success_seeds"] == entry["done"] - 1
        assert entry["first_success_median"] == 2.0 and entry["first_success_q25"] == 2.0
        assert entry["first_success_q75"] == math.inf
        assert row["first_success_median"] == "2" and row["first_success_q75"] == "inf"


def test_a_member_that_never_started_is_pending_in_the_summary(tmp_path: Path) -> None:
    root, truth = fake_sweep(tmp_path)
    never = root / "safety.threshold-0.1_seed2"  # no run directory: the sweep stopped before it
    shutil.rmtree(never)
    entries = summarize(root)
    cell = next(e for e in entries if e["safety.threshold"] == "0.1")
    assert cell["members"] == 4 and cell["done"] == len(truth["0.1"]["violations"]) - 1
    assert cell["failed"] == 0


def test_the_summary_figure_draws_the_summary(tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    root, _ = fake_sweep(tmp_path)
    summarize(root)
    script = runpy.run_path(str(REPO / "paper_figs" / "sweep_summary.py"), run_name="script")
    fig, data = script["plot_summary"](root)
    saved = csv_rows(root / "summary.csv")
    assert data["labels"] == ["safety.threshold=0.05", "safety.threshold=0.1"]
    for ax, metric in zip(fig.axes, ("violations", "final_return"), strict=False):
        (line,) = ax.lines[:1]
        assert list(line.get_ydata()) == pytest.approx(
            [float(r[f"{metric}_median"]) for r in saved]
        )
    assert script["main"]([str(root), "--format", "png", "--out", str(tmp_path / "fig")]) == 0
    image = mpimg.imread(tmp_path / "fig" / "sweep_summary.png")
    assert image.shape[0] > 100 and image[..., :3].std() > 0.01  # not blank
