"""The rejections figure: Safe-PILCO's decisions drawn as recorded."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from _figure_helpers import assert_saved, by_gid

from safe_pilco.plotting import rejections


def test_rejections_draw_the_decisions(runs: dict[str, Path], tmp_path: Path) -> None:
    run = runs["lc"]
    decisions = [json.loads(x) for x in (run / "decisions.jsonl").read_text().splitlines()]
    result = rejections(run)
    (per_run,) = result.data["per_run"]
    np.testing.assert_allclose(per_run["penalty"], [d["penalty"] for d in decisions])
    np.testing.assert_array_equal(
        per_run["rejected"], [d["attempts"] - int(d["accepted"]) for d in decisions]
    )
    np.testing.assert_allclose(
        by_gid(result, "penalty[linear-cars]seed0").get_ydata(), [d["penalty"] for d in decisions]
    )
    # learned-episode numbers: the metrics index minus the 2 random rollouts (SMALL), plus 1
    np.testing.assert_array_equal(per_run["episodes"], [d["episode"] - 1 for d in decisions])
    assert_saved(result, tmp_path, "rejections")
