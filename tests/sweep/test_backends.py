"""Where members run: the local pool and Ray, failing members, a member that is not overwritten."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _sweep_helpers import TEST_ENV_ID, TINY, csv_rows, fake_run, quiet

from safe_pilco.cli import main
from safe_pilco.experiment.config import load_experiment
from safe_pilco.experiment.run_directory import read_metrics
from safe_pilco.plotting import find_runs
from safe_pilco.sweep import cores, execute_member, read_index, run_sweep


def test_local_grid_runs_every_member_once(tmp_path: Path, sweep_env: Path) -> None:
    root = tmp_path / "grid"
    grid = [("safety.threshold", ["0.05", "0.1"])]
    args = {"seeds": [0, 1], "grid": grid, "overrides": TINY, "workers": 2, "say": quiet}
    result = run_sweep("linear-cars", root, **args)
    assert result.ok, [r["error"] for r in result.rows]
    assert len(result.ran) == 4
    index = read_index(root)
    assert [(r["safety.threshold"], r["seed"]) for r in index] == [
        ("0.05", "0"),
        ("0.05", "1"),
        ("0.1", "0"),
        ("0.1", "1"),
    ]
    threads = max(1, cores() // 2)
    for row in index:
        run = root / row["member"]
        metrics = read_metrics(run)
        assert [int(m["episode"]) for m in metrics] == [0, 1]
        config = (run / "config.toml").read_text()
        assert f"seed = {row['seed']}" in config and f"threads = {threads}" in config
        assert f"threshold = {row['safety.threshold']}" in config
        learned = [m for m in metrics if m["kind"] == "learned"]
        assert row["status"] == "done" and row["attempts"] == "1" and row["error"] == ""
        assert int(row["violations"]) == sum(int(m["violations"]) for m in learned)
        assert float(row["final_return"]) == pytest.approx(float(learned[-1]["realised_return"]))
        assert float(row["wall_seconds"]) > 0
    # the sweep folder is a folder of ordinary runs for the figures
    assert sorted(p.name for p in find_runs([root])) == sorted(r["member"] for r in index)
    # the same command again runs nothing and touches no run
    stamps = {p: p.stat().st_mtime_ns for p in root.glob("*/checkpoint/state.json")}
    again = run_sweep("linear-cars", root, **args)
    assert again.ok and again.ran == []
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert [r["attempts"] for r in read_index(root)] == ["1"] * 4
    # summarize: one row per threshold, medians over the two seeds
    assert main(["summarize", str(root)]) == 0
    summary = csv_rows(root / "summary.csv")
    assert [s["safety.threshold"] for s in summary] == ["0.05", "0.1"]
    for s in summary:
        returns = [
            float(r["final_return"]) for r in index if r["safety.threshold"] == s[grid[0][0]]
        ]
        assert s["done"] == "2"
        assert float(s["final_return_median"]) == pytest.approx(np.median(returns), rel=1e-5)


def test_a_failing_member_is_recorded_and_the_others_finish(
    tmp_path: Path, sweep_env: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "fail"
    argv = ["sweep", "linear-cars", "--seeds", "0", "--out", str(root), "--workers", "1"]
    argv += [a for o in [*TINY, f"env={TEST_ENV_ID}"] for a in ("--set", o)]
    argv += ["--grid", "env_kwargs.crash=false,true", "--grid", "safety.threshold=0.05,2.0"]
    assert main(argv) == 1  # some member failed
    out = capsys.readouterr().out
    rows = {(r["env_kwargs.crash"], r["safety.threshold"]): r for r in read_index(root)}
    assert rows["false", "0.05"]["status"] == "done"
    crashed = rows["true", "0.05"]
    assert crashed["status"] == "failed"
    assert "RuntimeError: boom" in crashed["error"] and "step" in crashed["error"]  # traceback tail
    assert "boom" in out
    for crash in ("false", "true"):
        invalid = rows[crash, "2.0"]
        assert invalid["status"] == "failed" and "safety.threshold" in invalid["error"]
        assert not (root / invalid["member"]).exists()  # never started
    log = (root / "logs" / f"{crashed['member']}.log").read_text()
    assert "Traceback" in log and "boom" in log


def test_a_member_directory_of_another_configuration_is_not_overwritten(tmp_path: Path) -> None:
    other = load_experiment("linear-cars", [*TINY, "seed=5"])
    fake_run(tmp_path / "m", other, [])  # a started run (random episode only) of seed 5
    before = (tmp_path / "m" / "metrics.csv").read_text()
    config = load_experiment("linear-cars", [*TINY, "seed=0"])
    result = execute_member(str(tmp_path / "m"), config, str(tmp_path / "m.log"))
    assert result["status"] == "failed" and "differs" in result["error"]
    assert (tmp_path / "m" / "metrics.csv").read_text() == before


# --------------------------------------------------------------------------------- Ray backend
def test_ray_backend_runs_the_same_grid(tmp_path: Path, sweep_env: Path) -> None:
    pytest.importorskip("ray", reason="ray is not installed (pip install 'safe_pilco[ray]')")
    from safe_pilco.experiment.loop import run_experiment

    root = tmp_path / "ray"
    grid = [("safety.threshold", ["0.05", "0.1"])]
    result = run_sweep(
        "linear-cars",
        root,
        seeds=[0, 1],
        grid=grid,
        overrides=TINY,
        workers=2,
        threads=1,
        backend="ray",
        say=quiet,
    )
    assert result.ok, [r["error"] for r in result.rows]
    index = read_index(root)
    assert len(index) == 4 and all(r["status"] == "done" for r in index)
    # a member equals the same configuration run directly in this process
    row = index[3]
    config = load_experiment(
        "linear-cars", [*TINY, "threads=1", "safety.threshold=0.1", f"seed={row['seed']}"]
    )
    direct = run_experiment(config, tmp_path / "direct", progress=quiet)
    assert float(row["final_return"]) == pytest.approx(direct[-1]["realised_return"], abs=1e-9)
    # to rounding: this process may use the fused kernel, the workers the pure-torch path
    realised = float(read_metrics(root / row["member"])[-1]["realised_cost"])
    assert realised == pytest.approx(direct[-1]["realised_cost"], rel=1e-12)
