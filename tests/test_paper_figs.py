"""The paper figures (safe_pilco.figures, paper_figs/), drawn from small real runs of the loop.

A module fixture runs the learning loop briefly on four cheap configurations (linear cars with
and without Safe-PILCO, obstacle avoidance, mountain car); every figure is rendered from them,
saved as PNG and PDF, checked to be non-blank and to draw the run's own numbers.
"""

from __future__ import annotations

import argparse
import runpy
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import json
import re

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch

from safe_pilco import figures as F
from safe_pilco.runs import atomic_write_npz, load_npz, read_metrics

REPO = Path(__file__).resolve().parents[1]
SMALL = [
    "horizon=6",
    "random_rollouts=2",
    "iterations=2",
    "controller.num_basis=5",
    "policy.maxiter=5",
    "policy.initial_restarts=1",
    "model.restarts=1",
    "model.maxiter=30",
    "threads=1",
]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Four finished runs in one folder: lc (Safe-PILCO), unsafe, obstacle, mc."""
    from safe_pilco.experiments import load_experiment
    from safe_pilco.loop import run_experiment

    root = tmp_path_factory.mktemp("runs")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    out = {}
    try:
        for key, name in [
            ("lc", "linear-cars"),
            ("unsafe", "linear-cars-unsafe"),
            ("obstacle", "obstacle-avoidance"),
            ("mc", "mountain-car"),
        ]:
            out[key] = root / f"{name}-seed0"
            run_experiment(load_experiment(name, SMALL), out[key], progress=lambda _m: None)
    finally:
        torch.set_num_threads(before)
    return out


def _copy(run: Path, tmp_path: Path, name: str | None = None) -> Path:
    dest = tmp_path / (name or run.name)
    shutil.copytree(run, dest)
    return dest


def _by_gid(result: F.FigureResult, gid: str):
    found = result.figure.findobj(lambda a: a.get_gid() == gid)
    assert found, f"no artist with gid {gid!r}"
    return found[0]


def _assert_saved(result: F.FigureResult, out: Path, stem: str) -> None:
    paths = F.save_figure(result.figure, out, stem, formats=("png", "pdf"), dpi=40)
    assert [p.name for p in paths] == [f"{stem}.png", f"{stem}.pdf"]
    png, pdf = paths
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 1000
    image = mpimg.imread(png)[..., :3]
    assert image.var() > 1e-3, f"{png} looks blank"


def _learned(run: Path) -> list[int]:
    return [int(r["episode"]) for r in read_metrics(run) if r["kind"] == "learned"]


def _floats(rows: list[dict[str, str]], key: str) -> np.ndarray:
    return np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])


# ------------------------------------------------------------------------- learning curves
def test_learning_curve_draws_the_realised_and_predicted_costs(runs, tmp_path):
    result = F.learning_curves(runs["lc"])
    rows = read_metrics(runs["lc"])
    line = _by_gid(result, "realised_median")
    np.testing.assert_allclose(line.get_ydata(), _floats(rows, "realised_cost"))
    np.testing.assert_allclose(result.data["predicted"], _floats(rows, "predicted_cost"))
    np.testing.assert_allclose(
        result.data["predicted_halfwidth"], 2 * _floats(rows, "predicted_cost_std_bound")
    )
    legend = " ".join(t.get_text() for lg in result.figure.legends for t in lg.get_texts())
    assert "upper bound" in legend
    _assert_saved(result, tmp_path, "lc")


def test_learning_curves_median_and_quartiles_over_seeds_with_a_partial_run(runs, tmp_path):
    partial = _copy(runs["lc"], tmp_path, "partial")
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
    result = F.learning_curves([runs["lc"], partial])
    cost = _floats(read_metrics(runs["lc"]), "realised_cost")
    np.testing.assert_allclose(result.data["median"][:2], cost[:2] + 0.5)
    np.testing.assert_allclose(result.data["q25"][:2], cost[:2] + 0.25)
    np.testing.assert_allclose(result.data["median"][2:], cost[2:])  # only one run there
    assert np.isnan(result.data["realised"][1, 2:]).all()


# ------------------------------------------------------------------------------ prediction
@pytest.mark.parametrize("key", ["lc", "mc"])
def test_prediction_draws_the_predicted_band_and_the_realised_states(runs, tmp_path, key):
    run = runs[key]
    last = _learned(run)[-1]
    arrays = load_npz(run / "episodes" / f"{last:03d}.npz")
    result = F.long_term_prediction(run)
    assert result.data["episode"] == last
    for d in range(arrays["states"].shape[1]):
        np.testing.assert_allclose(
            _by_gid(result, f"mean_{d}").get_ydata(), arrays["predicted_means"][:, d]
        )
        np.testing.assert_allclose(
            _by_gid(result, f"realised_{d}").get_ydata(), arrays["states"][:, d]
        )
    np.testing.assert_allclose(
        result.data["std"] ** 2, np.diagonal(arrays["predicted_covs"], axis1=1, axis2=2)
    )
    if key == "mc":
        _assert_saved(result, tmp_path, "prediction")


# ---------------------------------------------------------------------------- trajectories
def test_trajectories_of_linear_cars_in_the_crossing_plane(runs, tmp_path):
    from matplotlib.patches import Ellipse, Rectangle

    run = runs["lc"]
    result = F.trajectories(run)
    assert result.data["dims"] == [0, 2]
    for e in _learned(run):
        states = load_npz(run / "episodes" / f"{e:03d}.npz")["states"]
        np.testing.assert_allclose(result.data["trajectories"][e], states[:, [0, 2]])
        np.testing.assert_allclose(_by_gid(result, f"episode_{e}").get_xydata(), states[:, [0, 2]])
    ax = result.figure.axes[0]
    boxes = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_label() == "unsafe region"]
    assert len(boxes) == 1 and boxes[0].get_xy() == (-1.0, -1.0) and boxes[0].get_width() == 2.0
    planned = load_npz(run / "episodes" / f"{result.data['episode']:03d}.npz")
    assert sum(isinstance(p, Ellipse) for p in ax.patches) == len(planned["predicted_means"])
    n_viol = sum(
        int(load_npz(run / "episodes" / f"{e:03d}.npz")["violations"].sum()) for e in _learned(run)
    )
    assert len(result.data["violations"]["learned"]) == n_viol


def test_trajectories_among_obstacles(runs, tmp_path):
    from matplotlib.patches import Circle

    result = F.trajectories(runs["obstacle"])
    assert result.data["dims"] == [0, 1]
    circles = [p for p in result.figure.axes[0].patches if isinstance(p, Circle)]
    assert len(circles) == 1
    assert circles[0].center == (2.0, 2.0) and circles[0].radius == 0.8
    _assert_saved(result, tmp_path, "trajectories")


def test_two_sigma_ellipse_geometry():
    e = F._ellipse(np.array([1.0, 2.0]), np.array([[4.0, 0.0], [0.0, 1.0]]))
    assert e.center == (1.0, 2.0) and np.isclose(e.width, 8.0) and np.isclose(e.height, 4.0)
    assert np.isclose(np.cos(np.radians(e.angle)) ** 2, 1.0)  # major axis along x
    rot = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    e = F._ellipse(np.zeros(2), rot @ np.diag([9.0, 0.25]) @ rot.T)
    assert np.isclose(e.width, 12.0) and np.isclose(e.height, 2.0)
    assert np.isclose(np.tan(np.radians(e.angle)), np.tan(0.5))


def test_plane_regions_fall_back_to_the_environment_obstacles():
    config = {
        "env": "SafePilco/ObstacleNavigation-v0",
        "env_kwargs": {},
        "safety": {"constraints": []},
    }
    (default,) = F._plane_regions(config)
    assert (default.kind, default.center, default.radius) == ("circle", (2.0, 2.0), 0.8)
    config["env_kwargs"] = {"obstacles": [[1.0, 0.5, 0.3], [3.0, 3.0, 0.5]]}
    assert [r.center for r in F._plane_regions(config)] == [(1.0, 0.5), (3.0, 3.0)]
    assert F._plane_regions({**config, "env": "SafePilco/LinearCars-v0"}) == []


# ----------------------------------------------------------------------------- calibration
def test_calibration_counts_every_predicted_step_and_each_violation(runs, tmp_path):
    run = runs["obstacle"]
    steps = violations = 0
    for e in _learned(run):
        arrays = load_npz(run / "episodes" / f"{e:03d}.npz")
        L = arrays["actions"].shape[0]
        steps += min(L, arrays["predicted_violation_prob"].shape[0])
        violations += int((arrays["constraint_values"][:L] > 0).sum())
    result = F.risk_calibration(run)
    (stats,) = result.data["per_constraint"]
    assert result.data["source"] == "constraint_values > 0"
    assert stats["counts"].sum() == steps and stats["positives"].sum() == violations
    by_states = F.risk_calibration(run, outcome="states", binning="uniform")
    assert by_states.data["source"].startswith("configured constraints")
    assert by_states.data["per_constraint"][0]["counts"].sum() == steps
    assert by_states.data["per_constraint"][0]["positives"].sum() == violations
    _assert_saved(result, tmp_path, "calibration")


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    k, n = np.array([0, 3, 5, 10, 0]), np.array([10, 40, 10, 10, 0])
    lo, hi = F.wilson_interval(k, n)
    for i in range(4):
        ref = binomtest(int(k[i]), int(n[i])).proportion_ci(method="wilson")
        np.testing.assert_allclose([lo[i], hi[i]], [ref.low, ref.high], atol=1e-12)
    assert np.isnan(lo[4]) and np.isnan(hi[4])


# ---------------------------------------------------------------------------- rejections
def test_rejections_draw_the_decisions(runs, tmp_path):
    run = runs["lc"]
    decisions = [json.loads(x) for x in (run / "decisions.jsonl").read_text().splitlines()]
    result = F.rejections(run)
    (per_run,) = result.data["per_run"]
    np.testing.assert_allclose(per_run["penalty"], [d["penalty"] for d in decisions])
    np.testing.assert_array_equal(
        per_run["rejected"], [d["attempts"] - int(d["accepted"]) for d in decisions]
    )
    np.testing.assert_allclose(
        _by_gid(result, "penalty_seed0").get_ydata(), [d["penalty"] for d in decisions]
    )
    _assert_saved(result, tmp_path, "rejections")


# -------------------------------------------------------------------- safety vs performance
def test_safety_performance_with_one_and_with_several_thresholds(runs, tmp_path):
    result = F.safety_performance(runs["lc"], runs["unsafe"])
    safe_rows, unsafe_rows = read_metrics(runs["lc"]), read_metrics(runs["unsafe"])
    np.testing.assert_allclose(result.data["safe_violations"][0], _floats(safe_rows, "violations"))
    np.testing.assert_allclose(
        result.data["unsafe_return"][0], _floats(unsafe_rows, "realised_return")
    )
    np.testing.assert_allclose(
        _by_gid(result, "penalty_seed0").get_ydata(), _floats(safe_rows, "penalty")
    )
    _assert_saved(result, tmp_path, "safety")
    other = _copy(runs["lc"], tmp_path, "eps")
    text = (other / "config.toml").read_text()
    assert "threshold = 0.05" in text
    (other / "config.toml").write_text(text.replace("threshold = 0.05", "threshold = 0.2"))
    several = F.safety_performance([runs["lc"], other], runs["unsafe"])
    assert several.data["epsilons"] == [0.05, 0.2]
    assert len(several.data["eps_violations"]) == 2


# ---------------------------------------------------------------------------- model check
def test_model_check_predicts_the_held_out_last_episode_without_touching_the_run(runs, tmp_path):
    run = runs["mc"]  # normalised states: the increments must come back in raw units
    watched = ["metrics.csv", "decisions.jsonl", "data.npz"]
    before = {f: ((run / f).read_bytes(), (run / f).stat().st_mtime_ns) for f in watched}
    result = F.model_check(run)
    assert {f: ((run / f).read_bytes(), (run / f).stat().st_mtime_ns) for f in watched} == before
    data = load_npz(run / "data.npz")
    last = int(data["episode"].max())
    states = load_npz(run / "episodes" / f"{last:03d}.npz")["states"]
    np.testing.assert_allclose(result.data["realised"], np.diff(states, axis=0), atol=1e-12)
    assert result.data["num_train"] == int((data["episode"] != last).sum())
    assert result.data["predicted"].shape == result.data["std"].shape == (len(states) - 1, 2)
    assert (result.data["std"] > 0).all()
    assert ((result.data["coverage"] >= 0) & (result.data["coverage"] <= 1)).all()
    np.testing.assert_allclose(_by_gid(result, "model_check_0").get_xdata(), np.diff(states[:, 0]))
    _assert_saved(result, tmp_path, "model_check")


# --------------------------------------------------------------------------- missing data
def test_missing_files_and_keys_raise_figure_data_errors(runs, tmp_path):
    run = _copy(runs["lc"], tmp_path)
    first, last = _learned(run)
    (run / "episodes" / f"{last:03d}.npz").unlink()
    with pytest.raises(F.FigureDataError, match=re.escape(f"episodes/{last:03d}.npz")) as info:
        F.long_term_prediction(run, last)
    assert info.value.missing == f"episodes/{last:03d}.npz" and info.value.run_dir == run
    assert F.long_term_prediction(run).data["episode"] == first  # plots what exists
    arrays = load_npz(run / "episodes" / f"{first:03d}.npz")
    del arrays["predicted_covs"]
    atomic_write_npz(run / "episodes" / f"{first:03d}.npz", arrays)
    with pytest.raises(F.FigureDataError, match="predicted_covs"):
        F.long_term_prediction(run, first)
    (run / "decisions.jsonl").unlink()
    with pytest.raises(F.FigureDataError, match=re.escape("decisions.jsonl")):
        F.rejections(run)
    (run / "checkpoint" / "state.json").unlink()
    with pytest.raises(F.FigureDataError, match=re.escape("checkpoint/state.json")):
        F.model_check(run)
    (run / "metrics.csv").unlink()
    with pytest.raises(F.FigureDataError, match=re.escape("metrics.csv")):
        F.learning_curves(run)
    with pytest.raises(F.FigureDataError, match="predicted_violation_prob"):
        F.risk_calibration(runs["mc"])
    with pytest.raises(F.FigureDataError, match=re.escape("safety.constraints")):
        F.trajectories(runs["mc"])
    with pytest.raises(F.FigureDataError, match=re.escape("decisions.jsonl has no decisions")):
        F.rejections(runs["mc"])


# ------------------------------------------------------------------- make_all, CLI, scripts
def test_make_all_groups_runs_and_says_what_it_skips(runs, tmp_path, capsys):
    make_all = runpy.run_path(str(REPO / "paper_figs" / "make_all.py"), run_name="make_all")
    folder = runs["lc"].parent
    only = ["learning_curves", "calibration", "safety_performance"]
    rc = make_all["main"]([str(folder), "--out", str(tmp_path), "--format", "png", "--dpi", "30",
                           "--only", *only])  # fmt: skip
    assert rc == 0
    made = sorted(p.name for p in tmp_path.iterdir())
    for name in ["linear-cars", "linear-cars-unsafe", "obstacle-avoidance", "mountain-car"]:
        assert f"{name}_learning_curves.png" in made
    assert "linear-cars_vs_linear-cars-unsafe_safety_performance.png" in made
    assert "linear-cars_calibration.png" in made and "mountain-car_calibration.png" not in made
    err = capsys.readouterr().err
    assert "skipped calibration of mountain-car" in err and "predicted_violation_prob" in err


def test_figures_command_reports_missing_data(runs, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="safe-pilco")
    F.add_figures_command(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(
        ["figures", str(runs["mc"]), "--out", str(tmp_path), "--only", "calibration"]
    )
    assert args.func(args) == 1
    assert "predicted_violation_prob" in capsys.readouterr().err
    args = parser.parse_args(
        ["figures", str(runs["mc"]), "--out", str(tmp_path), "--only", "learning_curves",
         "--format", "png", "--dpi", "30"]
    )  # fmt: skip
    assert args.func(args) == 0
    assert (tmp_path / "mountain-car_learning_curves.png").exists()


def test_every_figure_has_a_script(runs, tmp_path):
    for name in F.FIGURES:
        assert (REPO / "paper_figs" / f"{name}.py").is_file()
    script = runpy.run_path(str(REPO / "paper_figs" / "rejections.py"), run_name="script")
    rc = script["main"]([str(runs["lc"]), "--out", str(tmp_path), "--format", "png", "--dpi", "30"])
    assert rc == 0 and (tmp_path / "linear-cars_rejections.png").exists()
    assert script["main"]([str(runs["mc"]), "--out", str(tmp_path)]) == 1
