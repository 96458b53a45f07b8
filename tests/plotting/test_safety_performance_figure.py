"""The Safe-PILCO against PILCO figure, with one and with several thresholds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _figure_helpers import assert_saved, by_gid, copy_run, floats

from safe_pilco.experiment.run_directory import read_metrics
from safe_pilco.plotting import safety_performance


def test_safety_performance_with_one_and_with_several_thresholds(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    result = safety_performance([runs["lc"], runs["unsafe"]])
    safe, unsafe = "linear-cars (Safe-PILCO)", "linear-cars-unsafe (PILCO)"
    assert result.data["safe"] == [safe] and result.data["unsafe"] == [unsafe]
    safe_rows, unsafe_rows = read_metrics(runs["lc"]), read_metrics(runs["unsafe"])
    np.testing.assert_allclose(result.data["violations"][safe][0], floats(safe_rows, "violations"))
    np.testing.assert_allclose(
        result.data["returns"][unsafe][0], floats(unsafe_rows, "realised_return")
    )
    np.testing.assert_allclose(
        by_gid(result, f"penalty[{safe}]seed0").get_ydata(), floats(safe_rows, "penalty")
    )
    assert_saved(result, tmp_path, "safety")
    other = copy_run(runs["lc"], tmp_path, "eps")
    text = (other / "config.toml").read_text()
    assert "threshold = 0.05" in text
    (other / "config.toml").write_text(text.replace("threshold = 0.05", "threshold = 0.2"))
    several = safety_performance([runs["lc"], other, runs["unsafe"]])
    # the two thresholds are two groups, never pooled
    assert several.data["safe"] == [
        "linear-cars (Safe-PILCO): safety.threshold=0.05",
        "linear-cars (Safe-PILCO): safety.threshold=0.2",
    ]
    assert several.data["epsilons"] == [0.05, 0.2]
    assert len(several.data["eps_violations"]) == 2
