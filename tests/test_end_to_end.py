"""Full experiment runs (``slow``: deselected by default; ``pytest -m slow`` runs them).

The default suite runs a short version of the loop (tests/experiment/test_loop.py); these run the real
configurations and check the published outcome.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from safe_pilco.experiment.config import load_experiment
from safe_pilco.experiment.loop import run_experiment


@pytest.mark.slow
def test_mountain_car_reaches_the_goal_within_five_learned_episodes(tmp_path: Path) -> None:
    rows = run_experiment(
        load_experiment("mountain-car", ["threads=1"]), tmp_path / "mc", progress=lambda _m: None
    )
    learned = [r for r in rows if r["kind"] == "learned"]
    assert len(learned) == 5
    assert any(int(r["success"]) for r in learned)


@pytest.mark.slow
def test_linear_cars_safe_pilco_never_collides_in_learned_episodes(tmp_path: Path) -> None:
    rows = run_experiment(
        load_experiment("linear-cars", ["threads=1"]), tmp_path / "lc", progress=lambda _m: None
    )
    learned = [r for r in rows if r["kind"] == "learned"]
    assert learned and all(int(r["violations"]) == 0 for r in learned)
    assert int(learned[-1]["success"]) == 1
