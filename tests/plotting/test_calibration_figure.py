"""The calibration figure: every predicted step and each violation counted."""

from __future__ import annotations

from pathlib import Path

from _figure_helpers import assert_saved, learned

from safe_pilco.experiment.run_directory import load_npz
from safe_pilco.plotting import risk_calibration


def test_calibration_counts_every_predicted_step_and_each_violation(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    run = runs["obstacle"]
    steps = violations = 0
    for e in learned(run):
        arrays = load_npz(run / "episodes" / f"{e:03d}.npz")
        L = arrays["actions"].shape[0]
        steps += min(L, arrays["predicted_violation_prob"].shape[0])
        violations += int((arrays["constraint_values"][:L] > 0).sum())
    result = risk_calibration(run)
    assert result.data["groups"] == ["obstacle-avoidance"] and result.data["missing"] == []
    group = result.data["per_group"]["obstacle-avoidance"]
    (stats,) = group["per_constraint"]
    assert group["source"] == "constraint_values > 0"
    assert stats["counts"].sum() == steps and stats["positives"].sum() == violations
    by_states = risk_calibration(run, outcome="states", binning="uniform")
    group = by_states.data["per_group"]["obstacle-avoidance"]
    assert group["source"].startswith("configured constraints")
    assert group["per_constraint"][0]["counts"].sum() == steps
    assert group["per_constraint"][0]["positives"].sum() == violations
    assert_saved(result, tmp_path, "calibration")
