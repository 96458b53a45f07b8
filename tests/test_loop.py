"""The learning loop end to end: run directory contents, resume after a crash, reproducibility."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safe_pilco.experiments import load_experiment
from safe_pilco.loop import resume_experiment, run_experiment
from safe_pilco.runs import load_npz, read_metrics

TINY = [
    "horizon=6",
    "subs=5",
    "random_rollouts=2",
    "iterations=2",
    "controller.num_basis=5",
    "policy.maxiter=5",
    "policy.initial_restarts=1",
    "model.restarts=1",
    "model.maxiter=30",
]


def tiny_config(seed: int = 0) -> dict:
    return load_experiment("mountain-car", [*TINY, f"seed={seed}"])


def check_run_directory(run_dir: Path, episodes: int) -> None:
    assert (run_dir / "config.toml").is_file()
    rows = read_metrics(run_dir)
    assert [int(r["episode"]) for r in rows] == list(range(episodes))
    assert [r["kind"] for r in rows] == ["random"] * 2 + ["learned"] * (episodes - 2)
    data = load_npz(run_dir / "data.npz")
    steps = [int(r["steps"]) for r in rows]
    assert data["state"].shape[0] == sum(steps)
    assert np.array_equal(np.unique(data["episode"]), np.arange(episodes))
    for i in range(episodes):
        ep = load_npz(run_dir / "episodes" / f"{i:03d}.npz")
        assert ep["states"].shape[0] == steps[i] + 1
        np.testing.assert_array_equal(ep["states"][:-1], data["state"][data["episode"] == i])
        if rows[i]["kind"] == "learned":
            assert ep["predicted_means"].shape == (7, 2)
            assert float(rows[i]["predicted_cost"]) == pytest.approx(
                ep["predicted_cost_mean"].sum(), rel=1e-5
            )
    assert (run_dir / "checkpoint" / "state.json").is_file()


def test_short_loop_writes_a_complete_run_directory(tmp_path: Path) -> None:
    rows = run_experiment(tiny_config(), tmp_path / "run", progress=lambda _m: None)
    assert len(rows) == 4
    check_run_directory(tmp_path / "run", 4)


def test_same_seed_same_run(tmp_path: Path) -> None:
    run_experiment(tiny_config(3), tmp_path / "a", progress=lambda _m: None)
    run_experiment(tiny_config(3), tmp_path / "b", progress=lambda _m: None)
    a, b = load_npz(tmp_path / "a" / "data.npz"), load_npz(tmp_path / "b" / "data.npz")
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert (
        read_metrics(tmp_path / "a")[-1]["realised_cost"]
        == read_metrics(tmp_path / "b")[-1]["realised_cost"]
    )


def test_resume_after_kill_neither_loses_nor_repeats_episodes(tmp_path: Path) -> None:
    run_dir = tmp_path / "killed"
    overrides = " ".join(f"--set {o}" for o in TINY)
    cmd = [
        sys.executable,
        "-m",
        "safe_pilco.cli",
        "run",
        "mountain-car",
        "--out",
        str(run_dir),
        *overrides.split(),
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    deadline = time.monotonic() + 240
    metrics = run_dir / "metrics.csv"
    # Kill once the first learned episode has started (three episodes written, the fourth under way).
    while time.monotonic() < deadline and proc.poll() is None:
        if metrics.exists() and len(read_metrics(run_dir)) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read()}"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(read_metrics(run_dir))
    assert 3 <= done_before < 4
    rows = resume_experiment(run_dir, progress=lambda _m: None)
    assert len(rows) == 4
    check_run_directory(run_dir, 4)
    # The resumed run equals an uninterrupted one with the same configuration.
    reference = tmp_path / "reference"
    run_experiment(tiny_config(), reference, progress=lambda _m: None)
    a, b = load_npz(run_dir / "data.npz"), load_npz(reference / "data.npz")
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=0)


def test_unknown_config_key_is_named() -> None:
    from safe_pilco.experiments import ConfigError

    with pytest.raises(ConfigError, match=r"policy\.max_iter"):
        load_experiment("mountain-car", ["policy.max_iter=3"])
    with pytest.raises(ConfigError, match="horizon"):
        load_experiment("mountain-car", ["horizon=-1"])


def test_filter_and_mpc_hooks_record_interventions_and_plans(tmp_path: Path) -> None:
    short = ["horizon=8", "random_rollouts=2", "iterations=1", "model.restarts=1"]
    short += ["model.maxiter=30", "threads=1"]
    pilco = ["controller.num_basis=5", "policy.maxiter=3", "policy.initial_restarts=1"]
    hooks = ["safety.enabled=false", "filter.enabled=true", "filter.explore=true"]
    filtered = load_experiment("obstacle-avoidance", [*short, *pilco, *hooks])
    rows = run_experiment(filtered, tmp_path / "filtered", progress=lambda _m: None)
    metrics = read_metrics(tmp_path / "filtered")
    assert metrics[0]["interventions"] == ""  # no model before the first episode
    for i in (1, 2):  # the second random rollout and the learned one are filtered
        ep = load_npz(tmp_path / "filtered" / "episodes" / f"{i:03d}.npz")
        assert ep["filter_intervened"].shape == (int(metrics[i]["steps"]),)
        assert int(metrics[i]["interventions"]) == int(ep["filter_intervened"].sum())
        unchanged = ~ep["filter_intervened"]
        np.testing.assert_allclose(ep["actions"][unchanged], ep["filter_proposed"][unchanged])
    assert rows[-1]["kind"] == "learned"

    mpc = load_experiment("obstacle-avoidance-mpc", [*short, "mpc.horizon=5"])
    run_experiment(mpc, tmp_path / "mpc", progress=lambda _m: None)
    metrics = read_metrics(tmp_path / "mpc")
    assert [r["kind"] for r in metrics] == ["random", "random", "learned"]
    ep = load_npz(tmp_path / "mpc" / "episodes" / "002.npz")
    assert ep["mpc_planned_states"].shape == (8, 6, 4)
    np.testing.assert_allclose(ep["mpc_planned_states"][:, 0], ep["states"][:-1])
    assert ep["mpc_solved"].all()


def test_auto_model_switches_to_the_sparse_gp_and_resumes_it(tmp_path: Path) -> None:
    # 2 random episodes of 6 steps: n = 12 at the first learned episode, 18 at the second
    config = load_experiment(
        "mountain-car",
        [*TINY, "iterations=2", "model.sparse_above=15", "model.inducing=8"],
    )
    run_experiment(config, tmp_path / "run", progress=lambda _m: None)
    rows = read_metrics(tmp_path / "run")
    assert [r["model_type"] for r in rows] == ["", "", "exact", "sparse-8"]
    model = load_npz(tmp_path / "run" / "checkpoint" / "model.npz")
    assert model["inducing"].shape == (8, 3)  # (M, state + action)
    from safe_pilco.loop import load_run
    from safe_pilco.models import SparseMGPR

    loop = load_run(tmp_path / "run")
    assert isinstance(loop.model, SparseMGPR)
    np.testing.assert_array_equal(loop.model.inducing.detach().numpy(), model["inducing"])


def test_batched_policy_restarts_run_in_the_loop(tmp_path: Path) -> None:
    config = load_experiment(
        "mountain-car", [*TINY, "iterations=1", "policy.initial_restarts=3", "policy.batched=true"]
    )
    rows = run_experiment(config, tmp_path / "run", progress=lambda _m: None)
    assert rows[-1]["kind"] == "learned" and np.isfinite(rows[-1]["predicted_cost"])
    ctrl = load_npz(tmp_path / "run" / "checkpoint" / "controller.npz")
    assert ctrl["centres"].shape == (5, 2)  # a single (unbatched) controller is kept
