"""Missing files and keys: each figure raises a FigureDataError naming what is missing."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from _figure_helpers import copy_run, learned

from safe_pilco.errors import SafePilcoError
from safe_pilco.experiment.run_directory import atomic_write_npz, load_npz
from safe_pilco.plotting import (
    FigureDataError,
    learning_curves,
    long_term_prediction,
    model_check,
    rejections,
    risk_calibration,
    safety_performance,
    trajectories,
)


def test_missing_files_and_keys_raise_figure_data_errors(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    run = copy_run(runs["lc"], tmp_path)
    first, last = learned(run)
    (run / "episodes" / f"{last:03d}.npz").unlink()
    with pytest.raises(FigureDataError, match=re.escape(f"episodes/{last:03d}.npz")) as info:
        long_term_prediction(run, last - 1)  # learned-episode number: 2 random rollouts
    assert info.value.missing == f"episodes/{last:03d}.npz" and info.value.run_dir == run
    assert isinstance(info.value, SafePilcoError)  # the command reports it in one line
    drawn = long_term_prediction(run).data["per_group"]["linear-cars"]
    assert drawn["episode"] == first - 1  # plots what exists
    arrays = load_npz(run / "episodes" / f"{first:03d}.npz")
    del arrays["predicted_covs"]
    atomic_write_npz(run / "episodes" / f"{first:03d}.npz", arrays)
    with pytest.raises(FigureDataError, match="predicted_covs"):
        long_term_prediction(run, first - 1)
    (run / "decisions.jsonl").unlink()
    with pytest.raises(FigureDataError, match=re.escape("decisions.jsonl")):
        rejections(run)
    (run / "checkpoint" / "state.json").unlink()
    with pytest.raises(FigureDataError, match=re.escape("checkpoint/state.json")):
        model_check(run)
    (run / "metrics.csv").unlink()
    with pytest.raises(FigureDataError, match=re.escape("metrics.csv")):
        learning_curves(run)
    with pytest.raises(FigureDataError, match="predicted_violation_prob"):
        risk_calibration(runs["mc"])
    with pytest.raises(FigureDataError, match=re.escape("safety.constraints")):
        trajectories(runs["mc"])
    with pytest.raises(FigureDataError, match=re.escape("decisions.jsonl has no decisions")):
        rejections(runs["mc"])
    with pytest.raises(FigureDataError, match=re.escape("safety.enabled = false")):
        safety_performance(runs["mc"])
