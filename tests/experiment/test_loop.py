"""The learning loop end to end: run directory contents, resume after a crash, reproducibility."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safe_pilco.experiment import loop as loop_module
from safe_pilco.experiment import run_directory as runs_module
from safe_pilco.experiment.config import ConfigError, load_experiment
from safe_pilco.experiment.loop import resume_experiment, run_experiment
from safe_pilco.experiment.run_directory import (
    CheckpointWarning,
    RunDirectory,
    load_npz,
    read_metrics,
)
from safe_pilco.models import MGPR
from safe_pilco.pilco import PILCO

#: metrics.csv columns that measure time (they differ between identical runs).
TIMING = ("model_seconds", "policy_seconds", "rollout_seconds")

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
    "threads=1",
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


def assert_same_run(a: Path, b: Path) -> None:
    """Two run directories hold the same results: metrics (minus timings), every array of
    data.npz and of each episode file, the decisions and the configuration."""
    rows_a, rows_b = read_metrics(a), read_metrics(b)
    assert len(rows_a) == len(rows_b)
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert {k: v for k, v in ra.items() if k not in TIMING} == {
            k: v for k, v in rb.items() if k not in TIMING
        }
    for name in ["data.npz", *sorted(p.name for p in (a / "episodes").iterdir())]:
        path_a = a / name if name == "data.npz" else a / "episodes" / name
        path_b = b / name if name == "data.npz" else b / "episodes" / name
        arr_a, arr_b = load_npz(path_a), load_npz(path_b)
        assert sorted(arr_a) == sorted(arr_b), name
        for key in arr_a:
            np.testing.assert_array_equal(arr_a[key], arr_b[key], err_msg=f"{name}:{key}")
    assert sorted(p.name for p in (a / "episodes").iterdir()) == sorted(
        p.name for p in (b / "episodes").iterdir()
    )
    assert (a / "decisions.jsonl").read_text() == (b / "decisions.jsonl").read_text()
    assert (a / "config.toml").read_text() == (b / "config.toml").read_text()


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted tiny run (seed 0), shared by the tests that compare against it."""
    out = tmp_path_factory.mktemp("reference") / "run"
    run_experiment(tiny_config(), out, progress=lambda _m: None)
    return out


def test_short_loop_writes_a_complete_run_directory(reference: Path) -> None:
    assert len(read_metrics(reference)) == 4
    check_run_directory(reference, 4)
    assert (reference / "checkpoint.prev" / "state.json").is_file()
    state = json.loads((reference / "checkpoint" / "state.json").read_text())
    previous = json.loads((reference / "checkpoint.prev" / "state.json").read_text())
    assert (state["iterations_done"], previous["iterations_done"]) == (4, 3)


def test_same_seed_same_run(reference: Path, tmp_path: Path) -> None:
    """Reproducibility: the same configuration and seed give an identical run directory."""
    run_experiment(tiny_config(), tmp_path / "again", progress=lambda _m: None)
    assert_same_run(reference, tmp_path / "again")


class InjectedFault(RuntimeError):
    pass


def _fail_on_call(monkeypatch: pytest.MonkeyPatch, owner: object, name: str, call: int) -> None:
    """Replace ``owner.name`` by a wrapper that raises :class:`InjectedFault` on call ``call``."""
    real = getattr(owner, name)
    count = 0

    def wrapper(*args, **kwargs):
        nonlocal count
        count += 1
        if count == call:
            raise InjectedFault(f"injected fault in {name}, call {call}")
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)


@pytest.mark.parametrize("stage", ["model_fit", "policy_search", "rollout", "checkpoint_write"])
def test_fault_at_every_stage_then_resume_equals_an_uninterrupted_run(
    stage: str, reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crash in the second learned episode (index 3) at each stage of the loop; the resumed
    run directory must equal the uninterrupted reference."""
    target = {
        "model_fit": (MGPR, "fit", 2),  # the second fit: episode 3
        "policy_search": (PILCO, "optimize_policy", 2),
        "rollout": (loop_module, "rollout", 4),  # 2 random + 2 learned rollouts
        # checkpoint files: model.npz, controller.npz after episodes 2 and 3; fail on the last
        "checkpoint_write": (runs_module, "atomic_write_npz", 4),
    }[stage]
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        _fail_on_call(patch, *target)
        with pytest.raises(InjectedFault):
            run_experiment(tiny_config(), run_dir, progress=lambda _m: None)
    done = len(read_metrics(run_dir))
    assert done == (4 if stage == "checkpoint_write" else 3)
    rows = resume_experiment(run_dir, progress=lambda _m: None)
    assert len(rows) == 4
    assert_same_run(reference, run_dir)


def test_a_run_directory_of_an_earlier_version_with_policy_batched_still_resumes(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Earlier versions wrote ``batched = false`` into ``[policy]`` of config.toml (batched
    restarts were removed since): such a run is read without the key and continues to the run
    it would have been; ``batched = true`` is refused with the reason."""
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        _fail_on_call(patch, PILCO, "optimize_policy", 2)
        with pytest.raises(InjectedFault):
            run_experiment(tiny_config(), run_dir, progress=lambda _m: None)
    config_path = run_dir / "config.toml"
    written = config_path.read_text()
    assert written.count("\ninitial_restarts = 1\n") == 1 and "batched" not in written
    old = written.replace("\ninitial_restarts = 1\n", "\ninitial_restarts = 1\nbatched = true\n")
    config_path.write_text(old)
    message = r"^policy\.batched: batched restarts were removed \(sequential restarts give the same"
    with pytest.raises(ConfigError, match=message):
        RunDirectory(run_dir).read_config()
    with pytest.raises(ConfigError, match=message):
        resume_experiment(run_dir, progress=lambda _m: None)
    config_path.write_text(old.replace("batched = true", "batched = false"))
    assert RunDirectory(run_dir).read_config() == tiny_config()
    rows = run_experiment(tiny_config(), run_dir, progress=lambda _m: None)  # the same command
    assert len(rows) == 4
    assert "batched = false" in config_path.read_text()  # the saved configuration is kept
    config_path.write_text(written)  # (assert_same_run compares config.toml's text too)
    assert_same_run(reference, run_dir)


def test_corrupted_checkpoint_falls_back_to_the_previous_one_and_the_run_is_unchanged(
    reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        _fail_on_call(patch, loop_module, "rollout", 4)
        with pytest.raises(InjectedFault):
            run_experiment(tiny_config(), run_dir, progress=lambda _m: None)
    controller = run_dir / "checkpoint" / "controller.npz"
    controller.write_bytes(controller.read_bytes()[:-7])  # truncated
    with pytest.warns(CheckpointWarning, match=r"checkpoint/controller\.npz: missing or does not"):
        rows = resume_experiment(run_dir, progress=lambda _m: None)
    assert len(rows) == 4
    assert_same_run(reference, run_dir)


def test_killed_between_the_checkpoint_renames_resumes_from_the_previous_generation(
    reference: Path, tmp_path: Path
) -> None:
    """``os._exit`` (no clean-up at all) in a subprocess just before ``checkpoint.new`` becomes
    ``checkpoint`` after the last episode: only ``checkpoint.prev`` is left to resume from."""
    run_dir = tmp_path / "run"
    script = f"""
import os, sys
from pathlib import Path
from safe_pilco.experiment.config import ConfigError, load_experiment
from safe_pilco.experiment.loop import run_experiment
real, count = os.replace, 0
def replace(src, dst):
    global count
    if Path(dst).name == "checkpoint":
        count += 1
        if count == 4:
            os._exit(17)
    real(src, dst)
os.replace = replace
run_experiment(load_experiment("mountain-car", {TINY!r}), {str(run_dir)!r}, progress=print)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 17, proc.stderr
    assert not (run_dir / "checkpoint").exists()
    assert (run_dir / "checkpoint.new" / "state.json").exists()
    with pytest.warns(
        CheckpointWarning, match=r"checkpoint: missing; resuming from .*checkpoint\.prev"
    ):
        rows = resume_experiment(run_dir, progress=lambda _m: None)
    assert len(rows) == 4
    assert_same_run(reference, run_dir)


def test_resume_after_kill_neither_loses_nor_repeats_episodes(
    reference: Path, tmp_path: Path
) -> None:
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
    assert_same_run(reference, run_dir)


def test_unknown_config_key_is_named() -> None:
    from safe_pilco.experiment.config import ConfigError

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
    assert model["_inducing"].shape == (8, 3)  # (M, state + action)
    from safe_pilco.experiment.loop import load_run
    from safe_pilco.models import SparseMGPR

    loop = load_run(tmp_path / "run")
    assert isinstance(loop.model, SparseMGPR)
    np.testing.assert_array_equal(loop.model.inducing.detach().numpy(), model["_inducing"])


def test_nan_objective_during_the_loop_is_rolled_back_and_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Inject a NaN objective at the third evaluation of the policy search: the run completes
    with finite controller parameters and the progress output reports the rollback."""
    real = PILCO._objective_or_none
    count = 0

    def flaky(self, objective=None):
        nonlocal count
        count += 1
        return None if count == 3 else real(self, objective)

    monkeypatch.setattr(PILCO, "_objective_or_none", flaky)
    messages: list[str] = []
    config = load_experiment("mountain-car", [*TINY, "iterations=1"])
    rows = run_experiment(config, tmp_path / "run", progress=messages.append)
    assert count > 3 and rows[-1]["kind"] == "learned"
    assert any(
        "restart 0: the objective became NaN/inf (rolled back to the last finite parameters)" in m
        for m in messages
    ), messages
    controller = load_npz(tmp_path / "run" / "checkpoint" / "controller.npz")
    assert all(np.isfinite(v).all() for v in controller.values())
    assert np.isfinite(float(rows[-1]["predicted_cost"]))


def _run_recording_searches(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch, events: list[str]
) -> list[str]:
    """Run the tiny experiment (one learned episode), appending "search" to ``events`` at each
    policy search; returns the progress messages."""
    real_search = PILCO.optimize_policy

    def search(self, *args, **kwargs):
        events.append("search")
        return real_search(self, *args, **kwargs)

    monkeypatch.setattr(PILCO, "optimize_policy", search)
    messages: list[str] = []
    config = load_experiment("mountain-car", [*TINY, "iterations=1"])
    run_experiment(config, run_dir, progress=messages.append)
    return messages


def test_the_kernel_is_loaded_with_announcement_before_the_first_policy_search(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The loop hands its progress output to ``fused.load_announced`` (which says when the
    kernel has to be compiled) before its first policy search, so the wait is explained and not
    counted in that search's time; resuming a finished run does not load it."""
    from safe_pilco.moments import fused

    events: list[str] = []
    real = fused.load_announced

    def announced(say):
        events.append("load")
        say("kernel ready")
        return real(say)

    monkeypatch.setattr(fused, "load_announced", announced)
    messages = _run_recording_searches(tmp_path / "run", monkeypatch, events)
    assert events == ["load", "search"]
    assert messages.count("kernel ready") == 1
    events.clear()
    resume_experiment(tmp_path / "run", progress=messages.append)
    assert events == []


def test_a_noise_variance_at_its_floor_is_saved_and_restored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fit can end with σ²_n exactly at model.noise_floor (exp of the raw parameter
    underflows); the checkpoint of such a run must restore, and give the same model back."""
    import torch

    from safe_pilco.experiment.loop import load_run

    real_fit = MGPR.fit

    def fit_to_the_floor(self, *args, **kwargs):
        result = real_fit(self, *args, **kwargs)
        with torch.no_grad():
            self._raw_noise[0] = -800.0  # exp(-800) == 0: σ²_n == noise_floor exactly
        return result

    monkeypatch.setattr(MGPR, "fit", fit_to_the_floor)
    run_experiment(tiny_config(), tmp_path / "run", progress=lambda _m: None)
    monkeypatch.undo()
    loop = load_run(tmp_path / "run")
    floor = loop.config.model.noise_floor
    assert float(loop.model.noise_variance.detach()[0]) == floor
    saved = load_npz(tmp_path / "run" / "checkpoint" / "model.npz")
    np.testing.assert_array_equal(
        loop.model.parameter_state()["_raw_noise"].numpy(), saved["_raw_noise"]
    )
