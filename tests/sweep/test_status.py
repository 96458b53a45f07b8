"""A member's summary metrics, read from its run directory."""

from __future__ import annotations

import math
from pathlib import Path

from _sweep_helpers import fake_run

from safe_pilco.experiment.config import load_experiment
from safe_pilco.sweep import run_metrics


def test_run_metrics_from_a_metrics_file(tmp_path: Path) -> None:
    config = load_experiment("linear-cars", ["iterations=3"])
    fake_run(tmp_path / "r", config, [(2, 1.0, 0), (0, 2.0, 1), (3, 4.0, 1)])
    m = run_metrics(tmp_path / "r")
    assert m["violations"] == 5  # learned episodes only (the random one had 9)
    assert m["violation_episodes"] == 2
    assert m["final_return"] == 4.0
    assert m["first_success"] == 2  # the second learning iteration
    assert m["successes"] == 2
    fake_run(tmp_path / "never", config, [(0, 1.0, 0)] * 3)
    assert run_metrics(tmp_path / "never")["first_success"] == math.inf
