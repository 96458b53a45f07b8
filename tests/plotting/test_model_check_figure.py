"""The model-check figure: held-out one-step predictions, the run untouched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _figure_helpers import assert_saved, by_gid

from safe_pilco.experiment.run_directory import load_npz
from safe_pilco.plotting import model_check


def test_model_check_predicts_the_held_out_last_episode_without_touching_the_run(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    run = runs["mc"]  # normalised states: the increments must come back in raw units
    watched = ["metrics.csv", "decisions.jsonl", "data.npz"]
    before = {f: ((run / f).read_bytes(), (run / f).stat().st_mtime_ns) for f in watched}
    result = model_check(run)
    assert result.data["groups"] == ["mountain-car"]
    check = result.data["per_group"]["mountain-car"]
    assert {f: ((run / f).read_bytes(), (run / f).stat().st_mtime_ns) for f in watched} == before
    data = load_npz(run / "data.npz")
    last = int(data["episode"].max())
    states = load_npz(run / "episodes" / f"{last:03d}.npz")["states"]
    np.testing.assert_allclose(check["realised"], np.diff(states, axis=0), atol=1e-12)
    assert check["num_train"] == int((data["episode"] != last).sum())
    assert check["predicted"].shape == check["std"].shape == (len(states) - 1, 2)
    assert (check["std"] > 0).all()
    assert ((check["coverage"] >= 0) & (check["coverage"] <= 1)).all()
    gid = "model_check[mountain-car]0"
    np.testing.assert_allclose(by_gid(result, gid).get_xdata(), np.diff(states[:, 0]))
    random_rollouts = 2  # SMALL: the held-out last episode is learned episode 2
    assert check["episode"] == last - random_rollouts + 1 == 2
    assert_saved(result, tmp_path, "model_check")
