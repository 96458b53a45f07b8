"""The scripts in paper_figs/ and the ``safe-pilco figures`` command."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest
from _figure_helpers import REPO

from safe_pilco.cli import main
from safe_pilco.plotting import FIGURES


def test_make_all_groups_runs_and_says_what_it_skips(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    make_all = runpy.run_path(str(REPO / "paper_figs" / "make_all.py"), run_name="make_all")
    folder = runs["lc"].parent
    only = ["learning_curves", "calibration", "safety_performance"]
    argv = [str(folder), "--out", str(tmp_path), "--format", "png", "--dpi", "30", "--only", *only]
    assert make_all["main"](argv) == 2  # mountain car has no calibration, no safe/unsafe pair
    err = capsys.readouterr().err
    assert "cannot draw calibration of mountain-car" in err and "predicted_violation_prob" in err
    assert make_all["main"]([*argv, "--partial"]) == 0
    made = sorted(p.name for p in tmp_path.iterdir())
    lc = "linear-cars_vs_linear-cars-unsafe"  # one environment: one family, two groups
    for name in [lc, "obstacle-avoidance", "mountain-car"]:
        assert f"{name}_learning_curves.png" in made
    assert f"{lc}_safety_performance.png" in made
    assert f"{lc}_calibration.png" in made and "mountain-car_calibration.png" not in made


def test_figures_command_reports_missing_data(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["figures", str(runs["mc"]), "--out", str(tmp_path), "--only", "calibration"]) == 2
    assert "predicted_violation_prob" in capsys.readouterr().err
    argv = ["figures", str(runs["mc"]), "--out", str(tmp_path), "--only", "learning_curves",
            "--format", "png", "--dpi", "30"]  # fmt: skip
    assert main(argv) == 0
    assert (tmp_path / "mountain-car_learning_curves.png").exists()


def test_every_figure_has_a_script(runs: dict[str, Path], tmp_path: Path) -> None:
    for name in FIGURES:
        assert (REPO / "paper_figs" / f"{name}.py").is_file()
    script = runpy.run_path(str(REPO / "paper_figs" / "rejections.py"), run_name="script")
    rc = script["main"]([str(runs["lc"]), "--out", str(tmp_path), "--format", "png", "--dpi", "30"])
    assert rc == 0 and (tmp_path / "linear-cars_rejections.png").exists()
    assert script["main"]([str(runs["mc"]), "--out", str(tmp_path)]) == 1


SCRIPT_INPUTS = {
    "learning_curves": (["lc", "unsafe"], "linear-cars_vs_linear-cars-unsafe_learning_curves"),
    "prediction": (["mc"], "mountain-car_prediction"),
    "trajectories": (["obstacle"], "obstacle-avoidance_trajectories"),
    "calibration": (["lc"], "linear-cars_calibration"),
    "rejections": (["lc"], "linear-cars_rejections"),
    "model_check": (["mc"], "mountain-car_model_check"),
}


@pytest.mark.parametrize("name", FIGURES)
def test_each_script_writes_its_figure(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    script = runpy.run_path(str(REPO / "paper_figs" / f"{name}.py"), run_name="script")
    out = ["--out", str(tmp_path), "--format", "png", "--dpi", "30"]
    if name == "safety_performance":
        argv = [str(runs["lc"]), str(runs["unsafe"]), *out]
        stem = "linear-cars_vs_linear-cars-unsafe_safety_performance"
    else:
        keys, stem = SCRIPT_INPUTS[name]
        argv = [*(str(runs[k]) for k in keys), *out]
    assert script["main"](argv) == 0
    assert (tmp_path / f"{stem}.png").is_file()
    assert f"wrote {tmp_path / stem}.png" in capsys.readouterr().out
    assert script["main"]([*argv, "--stem", "custom"]) == 0
    assert (tmp_path / "custom.png").is_file()
