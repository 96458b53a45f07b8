"""The learning-curves figure: realised and predicted costs, medians and quartiles over seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _figure_helpers import assert_saved, by_gid, copy_run, floats

from safe_pilco.experiment.run_directory import read_metrics
from safe_pilco.plotting import learning_curves


def test_learning_curve_draws_the_realised_and_predicted_costs(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    result = learning_curves(runs["lc"])
    rows = read_metrics(runs["lc"])
    assert result.data["groups"] == ["linear-cars"]
    data = result.data["per_group"]["linear-cars"]
    line = by_gid(result, "realised_median[linear-cars]")
    np.testing.assert_allclose(line.get_ydata(), floats(rows, "realised_cost"))
    # learned episodes on the x axis: the 2 random rollouts (SMALL) at -1 and 0
    np.testing.assert_array_equal(line.get_xdata(), [int(r["episode"]) - 1 for r in rows])
    np.testing.assert_allclose(data["predicted"], floats(rows, "predicted_cost"))
    np.testing.assert_allclose(
        data["predicted_halfwidth"], 2 * floats(rows, "predicted_cost_std_bound")
    )
    legend = " ".join(t.get_text() for lg in result.figure.legends for t in lg.get_texts())
    assert "upper bound" in legend
    assert_saved(result, tmp_path, "lc")


def test_learning_curves_median_and_quartiles_over_seeds_with_a_partial_run(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    partial = copy_run(runs["lc"], tmp_path, "partial")
    lines = (partial / "metrics.csv").read_text().splitlines()
    header, body = lines[0], lines[1:3]  # an interrupted run: 2 of 4 episodes
    fields = header.split(",")
    i = fields.index("realised_cost")
    shifted = []
    for line in body:
        cells = line.split(",")
        cells[i] = str(float(cells[i]) + 1.0)
        shifted.append(",".join(cells))
    (partial / "metrics.csv").write_text("\n".join([header, *shifted]) + "\n")
    result = learning_curves({"both": [runs["lc"], partial]})
    data = result.data["per_group"]["both"]
    cost = floats(read_metrics(runs["lc"]), "realised_cost")
    np.testing.assert_allclose(data["median"][:2], cost[:2] + 0.5)
    np.testing.assert_allclose(data["q25"][:2], cost[:2] + 0.25)
    np.testing.assert_allclose(data["median"][2:], cost[2:])  # only one run there
    assert np.isnan(data["realised"][1, 2:]).all()
