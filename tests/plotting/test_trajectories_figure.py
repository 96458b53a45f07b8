"""The trajectories figure: the constraint plane, regions, ellipses and violations."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from _figure_helpers import assert_saved, by_gid, learned

from safe_pilco.experiment.config import ExperimentConfig
from safe_pilco.experiment.run_directory import load_npz
from safe_pilco.plotting import trajectories
from safe_pilco.plotting.figures.trajectories import _plane_regions


def test_trajectories_of_linear_cars_in_the_crossing_plane(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    from matplotlib.patches import Ellipse, Rectangle

    run = runs["lc"]
    result = trajectories(run)
    data = result.data["per_group"]["linear-cars"]
    assert data["dims"] == [0, 2]
    for e in learned(run):
        states = load_npz(run / "episodes" / f"{e:03d}.npz")["states"]
        k = e - 2 + 1  # the learned-episode number (SMALL: 2 random rollouts)
        np.testing.assert_allclose(data["trajectories"][k], states[:, [0, 2]])
        gid = f"episode[linear-cars]{k}"
        np.testing.assert_allclose(by_gid(result, gid).get_xydata(), states[:, [0, 2]])
    ax = result.figure.axes[0]
    boxes = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_label() == "unsafe region"]
    assert len(boxes) == 1 and boxes[0].get_xy() == (-1.0, -1.0) and boxes[0].get_width() == 2.0
    planned = load_npz(run / "episodes" / f"{data['episode'] + 2 - 1:03d}.npz")
    assert sum(isinstance(p, Ellipse) for p in ax.patches) == len(planned["predicted_means"])
    n_viol = sum(
        int(load_npz(run / "episodes" / f"{e:03d}.npz")["violations"].sum()) for e in learned(run)
    )
    assert len(data["violations"]["learned"]) == n_viol
    bar = result.figure.axes[-1]  # the colour bar counts learned episodes from 1
    assert bar.get_ylabel() == "learned episode"
    assert list(bar.get_yticks()) == list(range(1, len(learned(run)) + 1))


def test_trajectories_among_obstacles(runs: dict[str, Path], tmp_path: Path) -> None:
    from matplotlib.patches import Circle

    result = trajectories(runs["obstacle"])
    assert result.data["per_group"]["obstacle-avoidance"]["dims"] == [0, 1]
    circles = [p for p in result.figure.axes[0].patches if isinstance(p, Circle)]
    assert len(circles) == 1
    assert circles[0].center == (2.0, 2.0) and circles[0].radius == 0.8
    assert_saved(result, tmp_path, "trajectories")


def test_plane_regions_fall_back_to_the_environment_obstacles() -> None:
    config = ExperimentConfig(env="SafePilco/ObstacleNavigation-v0")
    (default,) = _plane_regions(config)
    assert (default.kind, default.center, default.radius) == ("circle", (2.0, 2.0), 0.8)
    config = replace(config, env_kwargs={"obstacles": [[1.0, 0.5, 0.3], [3.0, 3.0, 0.5]]})
    assert [r.center for r in _plane_regions(config)] == [(1.0, 0.5), (3.0, 3.0)]
    assert _plane_regions(replace(config, env="SafePilco/LinearCars-v0")) == []
