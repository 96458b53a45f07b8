"""Seed sweeps and grids: parsing, safe member names, the index and summary, the local and Ray
backends, failures, and resuming a sweep killed mid-way."""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
import re
import runpy
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_pilco.cli import main
from safe_pilco.experiments import load_experiment, to_toml
from safe_pilco.figures import find_runs
from safe_pilco.runs import metrics_csv, read_metrics
from safe_pilco.sweep import (
    SweepError,
    cores,
    episodes_done,
    execute_member,
    expand,
    make_spec,
    member_dir,
    parse_grid,
    parse_seeds,
    quantile,
    read_index,
    run_metrics,
    run_sweep,
    safe_name,
    summarize,
)

# The cheapest linear-cars run: one random rollout and one learned episode of 5 steps.
REPO = Path(__file__).resolve().parents[1]

TINY = [
    "horizon=5",
    "iterations=1",
    "random_rollouts=1",
    "model.maxiter=5",
    "model.restarts=1",
    "policy.maxiter=3",
    "policy.initial_restarts=1",
    "controller.num_basis=5",
]

# A test environment: linear cars that can sleep in every step (to make a run slow enough to be
# killed mid-way) or crash in its first step. Written to a folder on sys.path; members reach it
# through gymnasium's "module:env-id" form.
TEST_ENVS = textwrap.dedent(
    """
    import time

    import gymnasium as gym
    from safe_pilco_envs.linear_cars import LinearCarsEnv


    class TestCars(LinearCarsEnv):
        def __init__(self, step_sleep=0.0, crash=False, **kwargs):
            super().__init__(**kwargs)
            self.step_sleep, self.crash = step_sleep, crash

        def step(self, action):
            if self.crash:
                raise RuntimeError("boom: the test environment crashed")
            time.sleep(self.step_sleep)
            return super().step(action)


    if "SweepTest/Cars-v0" not in gym.registry:
        gym.register("SweepTest/Cars-v0", entry_point=TestCars, max_episode_steps=1000)
    """
)
TEST_ENV_ID = "sweep_test_envs:SweepTest/Cars-v0"


@pytest.fixture
def sweep_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The test environment's module on sys.path (spawned workers inherit it) and the pure-torch
    moment matching in every worker (no waiting on a C++ build; the sweep does not depend on it)."""
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "sweep_test_envs.py").write_text(TEST_ENVS)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("SAFE_PILCO_NO_FUSED", "1")
    return folder


def _quiet(_message: str) -> None:
    pass


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ----------------------------------------------------------------------------------- parsing
def test_parse_seeds_ranges_and_lists() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,2,5-6") == [0, 2, 5, 6]
    assert parse_seeds("7") == [7]
    for bad, needle in [("3-1", "empty"), ("a", "integers"), ("-1", "integers"), ("1,1", "twice")]:
        with pytest.raises(SweepError, match=needle) as info:
            parse_seeds(bad)
        assert "--seeds" in str(info.value)


def test_parse_grid_keeps_toml_values_and_rejects_ambiguity() -> None:
    grid = parse_grid(["safety.threshold=0.01,0.05", "initial_state.std=[0.1, 0.2],[0.3, 0.4]"])
    assert grid == [
        ("safety.threshold", ["0.01", "0.05"]),
        ("initial_state.std", ["[0.1, 0.2]", "[0.3, 0.4]"]),
    ]
    assert parse_grid(['name="a,b",c']) == [("name", ['"a,b"', "c"])]
    for bad, needle in [
        (["horizon"], "key=value"),
        (["horizon=5,"], "non-empty"),
        (["seed=1,2"], "--seeds"),
        (["threads=1,2"], "threads"),
        (["horizon=5,5"], "twice"),
        (["horizon=5", "horizon=6"], "twice"),
    ]:
        with pytest.raises(SweepError, match=needle):
            parse_grid(bad)


# ------------------------------------------------------------------------------ member names
SAFE = re.compile(r"^[A-Za-z0-9_+][A-Za-z0-9._+-]*$")


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80))
def test_safe_name_is_a_plain_component(text: str) -> None:
    name = safe_name(text)
    assert SAFE.match(name), name
    assert len(name) <= 60 + 9
    if SAFE.match(text) and len(text) <= 60:
        assert name == text  # clean values stay readable


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30), st.text(max_size=30))
def test_different_values_get_different_names(a: str, b: str) -> None:
    if a != b:
        assert safe_name(a) != safe_name(b)


def test_member_directories_stay_inside_the_sweep(tmp_path: Path) -> None:
    values = ["../x", "/etc/passwd", "..", ".", "a/b", "a_b", "~", "-rf", "x" * 300]
    members = expand([("env_kwargs.path", values)], [0, 1])
    assert len({m.id for m in members}) == len(values) * 2
    for m in members:
        path = member_dir(tmp_path, m)
        assert path.resolve().parent == tmp_path.resolve()
        assert "/" not in m.id and not m.id.startswith((".", "-"))


def test_expand_is_the_cartesian_product_of_grid_and_seeds() -> None:
    grid = [("a", ["1", "2"]), ("b", ["x", "y", "z"])]
    members = expand(grid, [3, 4])
    expected = [
        ((("a", a), ("b", b)), s) for a in ("1", "2") for b in ("x", "y", "z") for s in (3, 4)
    ]
    assert [(m.params, m.seed) for m in members] == expected
    assert members[0].overrides() == ["a=1", "b=x", "seed=3"]
    assert [m.id for m in expand([], [0, 1])] == ["seed0", "seed1"]


# ---------------------------------------------------------------------------------- quantiles
def test_quantile_matches_numpy_on_finite_values() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 4, 7, 10):
        xs = rng.normal(size=n)
        for q in (0.0, 0.25, 0.5, 0.75, 1.0):
            assert quantile(list(xs), q) == pytest.approx(float(np.quantile(xs, q)), abs=1e-12)


def test_quantile_treats_never_as_the_largest_value() -> None:
    inf = math.inf
    assert quantile([1.0, 2.0, inf], 0.5) == 2.0
    assert quantile([1.0, 2.0, inf], 0.75) == inf  # between 2 and never: never
    assert quantile([1.0, 3.0, inf, inf], 0.25) == pytest.approx(2.5)
    assert quantile([inf, inf], 0.5) == inf
    assert math.isnan(quantile([], 0.5))
    with pytest.raises(ValueError, match="q"):
        quantile([1.0], 1.5)


# ------------------------------------------------------------------ metrics and summary (files)
def _fake_run(path: Path, config: dict, learned: list[tuple[int, float, int]]) -> None:
    """A finished run directory: one random episode, then ``(violations, return, success)``."""
    path.mkdir(parents=True)
    (path / "config.toml").write_text(to_toml(config))
    rows = [{"episode": 0, "kind": "random", "violations": 9, "realised_return": -50.0}]
    for i, (v, r, s) in enumerate(learned, start=1):
        rows.append(
            {
                "episode": i,
                "kind": "learned",
                "violations": v,
                "realised_return": r,
                "realised_cost": -r,
                "success": s,
            }
        )
    (path / "metrics.csv").write_text(metrics_csv(rows))
    (path / "checkpoint").mkdir()
    (path / "checkpoint" / "state.json").write_text(json.dumps({"iterations_done": len(rows)}))


def test_run_metrics_from_a_metrics_file(tmp_path: Path) -> None:
    config = load_experiment("linear-cars", ["iterations=3"])
    _fake_run(tmp_path / "r", config, [(2, 1.0, 0), (0, 2.0, 1), (3, 4.0, 1)])
    m = run_metrics(tmp_path / "r")
    assert m["violations"] == 5  # learned episodes only (the random one had 9)
    assert m["violation_episodes"] == 2
    assert m["final_return"] == 4.0
    assert m["first_success"] == 2  # the second learning iteration
    assert m["successes"] == 2
    _fake_run(tmp_path / "never", config, [(0, 1.0, 0)] * 3)
    assert run_metrics(tmp_path / "never")["first_success"] == math.inf


def _fake_sweep(tmp_path: Path) -> tuple[Path, dict[str, dict[str, list[float]]]]:
    """A sweep folder of finished fake runs: 2 thresholds × 4 seeds, one run unfinished."""
    grid = [("safety.threshold", ["0.05", "0.1"])]
    seeds = [0, 1, 2, 3]
    spec = make_spec("linear-cars", seeds, grid, ["iterations=2", "random_rollouts=1"])
    root = tmp_path / "sweep"
    root.mkdir()
    (root / "sweep.json").write_text(json.dumps(spec.to_json()))
    rng = np.random.default_rng(1)
    truth: dict[str, dict[str, list[float]]] = {}
    for m in spec.members():
        cfg = load_experiment("linear-cars", ["iterations=2", "random_rollouts=1", *m.overrides()])
        eps = m.params[0][1]
        if eps == "0.1" and m.seed == 3:
            # unfinished: config and metrics exist but the checkpoint is short
            _fake_run(member_dir(root, m), cfg, [(1, 1.0, 1)])
            continue
        v = [int(x) for x in rng.integers(0, 5, size=2)]
        r = [float(x) for x in rng.normal(size=2)]
        s = [0, 0] if m.seed == 0 else [0, 1]  # seed 0 never succeeds
        _fake_run(member_dir(root, m), cfg, list(zip(v, r, s, strict=True)))
        cell = truth.setdefault(eps, {"violations": [], "final_return": []})
        cell["violations"].append(sum(v))
        cell["final_return"].append(r[-1])
    return root, truth


def test_summarize_gives_median_and_iqr_per_cell(tmp_path: Path) -> None:
    root, truth = _fake_sweep(tmp_path)
    entries = summarize(root)
    assert [e["safety.threshold"] for e in entries] == ["0.05", "0.1"]
    saved = _csv_rows(root / "summary.csv")
    assert len(saved) == 2
    for entry, row in zip(entries, saved, strict=True):
        t = truth[entry["safety.threshold"]]
        assert entry["members"] == 4 and entry["done"] == len(t["violations"])
        for key in ("violations", "final_return"):
            assert entry[f"{key}_median"] == pytest.approx(np.median(t[key]))
            assert entry[f"{key}_q25"] == pytest.approx(np.percentile(t[key], 25))
            assert entry[f"{key}_q75"] == pytest.approx(np.percentile(t[key], 75))
            assert float(row[f"{key}_median"]) == pytest.approx(np.median(t[key]), rel=1e-5)
        # first successes: 0.05 -> (inf, 2, 2, 2), 0.1 -> (inf, 2, 2) (seed 3 unfinished);
        # sorted, the median is 2 in both, and the upper quartile lies between 2 and inf
        assert entry["success_seeds"] == entry["done"] - 1
        assert entry["first_success_median"] == 2.0 and entry["first_success_q25"] == 2.0
        assert entry["first_success_q75"] == math.inf
        assert row["first_success_median"] == "2" and row["first_success_q75"] == "inf"


def test_the_summary_figure_draws_the_summary(tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    root, _ = _fake_sweep(tmp_path)
    summarize(root)
    script = runpy.run_path(str(REPO / "paper_figs" / "sweep_summary.py"), run_name="script")
    fig, data = script["plot_summary"](root)
    saved = _csv_rows(root / "summary.csv")
    assert data["labels"] == ["safety.threshold=0.05", "safety.threshold=0.1"]
    for ax, metric in zip(fig.axes, ("violations", "final_return"), strict=False):
        (line,) = ax.lines[:1]
        assert list(line.get_ydata()) == pytest.approx(
            [float(r[f"{metric}_median"]) for r in saved]
        )
    assert script["main"]([str(root), "--format", "png", "--out", str(tmp_path / "fig")]) == 0
    image = mpimg.imread(tmp_path / "fig" / "sweep_summary.png")
    assert image.shape[0] > 100 and image[..., :3].std() > 0.01  # not blank


# ---------------------------------------------------------------------- folder and spec checks
def test_a_different_sweep_in_the_same_folder_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "s"
    # every member invalid (horizon = 0): recorded as failed without starting any process
    result = run_sweep(
        "linear-cars", root, seeds=[0], grid=[("horizon", ["0"])], workers=1, say=_quiet
    )
    assert not result.ok and result.ran == []
    (row,) = read_index(root)
    assert row["status"] == "failed" and "horizon" in row["error"]
    with pytest.raises(SweepError, match=r"different sweep.*seeds"):
        run_sweep("linear-cars", root, seeds=[0, 1], grid=[("horizon", ["0"])], say=_quiet)
    with pytest.raises(SweepError, match=r"different sweep.*overrides"):
        run_sweep(
            "linear-cars",
            root,
            seeds=[0],
            grid=[("horizon", ["0"])],
            overrides=["iterations=1"],
            say=_quiet,
        )
    # threads are not part of the sweep: another --threads or --set threads is the same sweep
    again = run_sweep(
        "linear-cars",
        root,
        seeds=[0],
        grid=[("horizon", ["0"])],
        overrides=["threads=3"],
        threads=1,
        say=_quiet,
    )
    assert again.count("failed") == 1
    other = tmp_path / "runs"
    (other / "something").mkdir(parents=True)
    with pytest.raises(SweepError, match="not a sweep folder"):
        run_sweep("linear-cars", other, seeds=[0], say=_quiet)


def test_two_drivers_on_one_folder_are_refused(tmp_path: Path) -> None:
    root = tmp_path / "s"
    root.mkdir()
    with open(root / ".sweep.lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(SweepError, match="another sweep is running"):
            run_sweep("linear-cars", root, seeds=[0], say=_quiet)


def test_bad_arguments_name_the_option(tmp_path: Path) -> None:
    for kwargs, needle in [
        ({"workers": 0}, "--workers"),
        ({"threads": 0}, "--threads"),
        ({"backend": "slurm"}, "--backend"),
        ({"address": "ray://x:1"}, "--address"),
        ({"seeds": []}, "--seeds"),
        ({"overrides": ["seed=3"]}, "--seeds"),
        ({"grid": [("horizon", ["5"])], "overrides": ["horizon=4"]}, "--grid"),
    ]:
        with pytest.raises(SweepError, match=needle):
            run_sweep("linear-cars", tmp_path / "x", **{"say": _quiet, **kwargs})
    assert main(["sweep", "linear-cars", "--seeds", "2-1", "--out", str(tmp_path / "y")]) == 2


# ------------------------------------------------------------------------- the local backend
def test_local_grid_runs_every_member_once(tmp_path: Path, sweep_env: Path) -> None:
    root = tmp_path / "grid"
    grid = [("safety.threshold", ["0.05", "0.1"])]
    args = {"seeds": [0, 1], "grid": grid, "overrides": TINY, "workers": 2, "say": _quiet}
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
    summary = _csv_rows(root / "summary.csv")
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


def test_a_killed_sweep_resumes_without_rerunning_finished_members(
    tmp_path: Path, sweep_env: Path
) -> None:
    root = tmp_path / "killed"
    overrides = [*TINY, "iterations=2", f"env={TEST_ENV_ID}", "env_kwargs.step_sleep=0.1"]
    argv = ["sweep", "linear-cars", "--seeds", "0-1", "--workers", "1", "--out", str(root)]
    argv += [a for o in overrides for a in ("--set", o)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(sweep_env), *sys.path]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "safe_pilco.cli", *argv],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    first, second = root / "seed0", root / "seed1"
    try:
        deadline = time.monotonic() + 120
        while not (episodes_done(first) == 3 and episodes_done(second) >= 1):
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline, "the sweep made no progress"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)  # the driver only: its pool worker must not go on
        proc.wait()
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    interrupted_at = episodes_done(second)
    assert 1 <= interrupted_at < 3
    # the index written by the killed driver: seed0 finished, seed1 was running
    assert [r["status"] for r in read_index(root)] == ["done", "running"]
    stamps = {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file()}
    result = run_sweep(
        "linear-cars", root, seeds=[0, 1], overrides=overrides, workers=1, say=_quiet
    )
    assert result.ok and result.ran == ["seed1"]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # seed0 untouched
    for run in (first, second):
        assert [int(m["episode"]) for m in read_metrics(run)] == [0, 1, 2]
    log0 = (root / "logs" / "seed0.log").read_text()
    log1 = (root / "logs" / "seed1.log").read_text()
    assert log0.count("=== start") == 1
    assert log1.count("=== start") == 2
    assert f"after {interrupted_at} of 3 episodes" in log1  # the loop resumed its checkpoint
    assert [(r["member"], r["status"], r["attempts"]) for r in read_index(root)] == [
        ("seed0", "done", "1"),
        ("seed1", "done", "2"),
    ]


def test_a_member_directory_of_another_configuration_is_not_overwritten(tmp_path: Path) -> None:
    other = load_experiment("linear-cars", [*TINY, "seed=5"])
    _fake_run(tmp_path / "m", other, [])  # a started run (random episode only) of seed 5
    before = (tmp_path / "m" / "metrics.csv").read_text()
    config = load_experiment("linear-cars", [*TINY, "seed=0"])
    result = execute_member(str(tmp_path / "m"), config, str(tmp_path / "m.log"))
    assert result["status"] == "failed" and "differs" in result["error"]
    assert (tmp_path / "m" / "metrics.csv").read_text() == before


# --------------------------------------------------------------------------------- Ray backend
def test_ray_backend_runs_the_same_grid(tmp_path: Path, sweep_env: Path) -> None:
    pytest.importorskip("ray", reason="ray is not installed (pip install 'safe_pilco[ray]')")
    from safe_pilco.loop import run_experiment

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
        say=_quiet,
    )
    assert result.ok, [r["error"] for r in result.rows]
    index = read_index(root)
    assert len(index) == 4 and all(r["status"] == "done" for r in index)
    # a member equals the same configuration run directly in this process
    row = index[3]
    config = load_experiment(
        "linear-cars", [*TINY, "threads=1", "safety.threshold=0.1", f"seed={row['seed']}"]
    )
    direct = run_experiment(config, tmp_path / "direct", progress=_quiet)
    assert float(row["final_return"]) == pytest.approx(direct[-1]["realised_return"], abs=1e-9)
    # to rounding: this process may use the fused kernel, the workers the pure-torch path
    realised = float(read_metrics(root / row["member"])[-1]["realised_cost"])
    assert realised == pytest.approx(direct[-1]["realised_cost"], rel=1e-12)
