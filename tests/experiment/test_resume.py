"""Kill-and-resume: a run killed with SIGKILL at any moment and resumed, in fresh processes, gives
the same run directory, bit for bit, as an uninterrupted run (timing columns aside).

Each run is a real ``safe-pilco`` process. The kill is deterministic: a wrapper around one
library function sends the process SIGKILL on its N-th call (no clean-up, no ``finally``, no
flush: what the operating system does to a killed process). The comparison covers metrics.csv,
data.npz, every episode file, decisions.jsonl, config.toml and both checkpoint generations.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from safe_pilco.experiment.run_directory import CheckpointWarning, load_npz, read_metrics

#: metrics.csv columns that measure time (they differ between identical runs).
TIMING = ("model_seconds", "policy_seconds", "rollout_seconds")

#: A short Safe-PILCO run of linear-cars: 2 random and 3 learned episodes, the risk, the
#: penalty and the decisions all saved.
SETTINGS = [
    "horizon=10",
    "random_rollouts=2",
    "iterations=3",
    "controller.num_basis=8",
    "policy.maxiter=8",
    "policy.initial_restarts=1",
    "model.restarts=1",
    "model.maxiter=25",
    "threads=1",
]
EXPERIMENT = ["linear-cars", "--seed", "3"]

#: A wrapper sends a signal (SIGKILL unless a fifth field names another) on call ``CALL`` of
#: ``MODULE.OWNER.NAME`` (env SAFE_PILCO_TEST_KILL = "MODULE:OWNER:NAME:CALL[:SIGNAL]").
DRIVER = """
import os, signal, sys
spec = os.environ.get("SAFE_PILCO_TEST_KILL")
if spec:
    import importlib
    module_name, owner_name, name, call, *sig = spec.split(":")
    sig = getattr(signal, sig[0] if sig else "SIGKILL")
    owner = importlib.import_module(module_name)
    if owner_name:
        owner = getattr(owner, owner_name)
    real, count = getattr(owner, name), 0
    def wrapper(*args, **kwargs):
        global count
        count += 1
        if count == int(call):
            os.kill(os.getpid(), sig)
        return real(*args, **kwargs)
    setattr(owner, name, wrapper)
from safe_pilco.cli import main
sys.exit(main(sys.argv[1:]))
"""

#: Five moments (the module, class, function and call on which the process is killed).
MOMENTS = {
    # after the first random episode's checkpoint, before the second episode
    "between_random_episodes": "safe_pilco.experiment.run_directory:RunDirectory:write_checkpoint:2",
    # inside the first model fit (an evaluation of the log evidence in L-BFGS)
    "inside_a_model_fit": "safe_pilco.models.mgpr:MGPR:_log_evidence:7",
    # right after the first learned episode was saved (the case that used to drift)
    "after_a_learned_episode": "safe_pilco.experiment.loop:LearningLoop:_learned_episode:2",
    # inside the second learned episode's policy search (an objective evaluation)
    "inside_a_policy_search": "safe_pilco.pilco:PILCO:propagate:14",
    # inside the last learned episode's rollout on the environment
    "inside_a_rollout": "safe_pilco.experiment.loop::rollout:5",
}


def safe_pilco(
    *args: str, kill: str | None = None, env: dict | None = None
) -> subprocess.CompletedProcess:
    full_env = {**os.environ, **(env or {})}
    full_env.pop("SAFE_PILCO_TEST_KILL", None)
    if kill:
        full_env["SAFE_PILCO_TEST_KILL"] = kill
    return subprocess.run(
        [sys.executable, "-c", DRIVER, *args],
        capture_output=True,
        text=True,
        env=full_env,
        timeout=600,
    )


def run_args(out: Path) -> list[str]:
    return ["run", *EXPERIMENT, "--out", str(out), *[a for s in SETTINGS for a in ("--set", s)]]


def _state_without_timing(path: Path) -> dict:
    state = json.loads(path.read_text())
    state.pop("state_sha256")
    state["rows"] = [{k: v for k, v in r.items() if k not in TIMING} for r in state["rows"]]
    return state


def assert_identical_runs(a: Path, b: Path) -> None:
    """Every file of two run directories is equal: bytes, or (metrics, checkpoint states) every
    field but the timings."""

    def files(root: Path) -> list[str]:
        return sorted(
            str(p.relative_to(root))
            for p in root.rglob("*")
            if p.is_file() and p.name != "owner.lock"
        )

    assert files(a) == files(b)
    for name in files(a):
        fa, fb = a / name, b / name
        if name == "metrics.csv":
            rows_a, rows_b = read_metrics(a), read_metrics(b)
            strip = [{k: v for k, v in r.items() if k not in TIMING} for r in rows_a]
            assert strip == [{k: v for k, v in r.items() if k not in TIMING} for r in rows_b]
        elif name.endswith("state.json"):
            assert _state_without_timing(fa) == _state_without_timing(fb), name
        elif name.endswith(".npz"):
            arr_a, arr_b = load_npz(fa), load_npz(fb)
            assert sorted(arr_a) == sorted(arr_b), name
            for key in arr_a:
                np.testing.assert_array_equal(arr_a[key], arr_b[key], err_msg=f"{name}:{key}")
            assert fa.read_bytes() == fb.read_bytes(), name
        else:
            assert fa.read_bytes() == fb.read_bytes(), name


#: The environment of each process on the two computation paths.
PATHS = {"fused": {"SAFE_PILCO_NO_FUSED": "0"}, "torch": {"SAFE_PILCO_NO_FUSED": "1"}}
#: The moments the pure-torch path is killed at in the default suite (all of them with -m slow).
TORCH_DEFAULT = ("after_a_learned_episode", "inside_a_policy_search")


@pytest.fixture(scope="module")
def uninterrupted_run(tmp_path_factory: pytest.TempPathFactory):
    """``uninterrupted_run(path)``: the uninterrupted run on that path (made once)."""
    made: dict[str, Path] = {}

    def get(path: str) -> Path:
        if path not in made:
            out = tmp_path_factory.mktemp(f"uninterrupted-{path}") / "run"
            proc = safe_pilco(*run_args(out), env=PATHS[path])
            assert proc.returncode == 0, proc.stderr
            assert len(read_metrics(out)) == 5
            made[path] = out
        return made[path]

    return get


@pytest.fixture(params=list(PATHS))
def kernel_path(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def uninterrupted(uninterrupted_run, kernel_path: str) -> Path:
    return uninterrupted_run(kernel_path)


CASES = [
    pytest.param(
        path,
        moment,
        marks=() if path == "fused" or moment in TORCH_DEFAULT else pytest.mark.slow,
        id=f"{path}-{moment}",
    )
    for path in PATHS
    for moment in MOMENTS
]


@pytest.mark.parametrize(("path", "moment"), CASES)
def test_killed_and_resumed_equals_the_uninterrupted_run(
    path: str, moment: str, uninterrupted_run, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    killed = safe_pilco(*run_args(out), kill=MOMENTS[moment], env=PATHS[path])
    assert killed.returncode == -9, (killed.returncode, killed.stderr)
    done = len(read_metrics(out)) if (out / "metrics.csv").exists() else 0
    assert done < 5
    resumed = safe_pilco("resume", str(out), env=PATHS[path])
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stderr == ""
    assert_identical_runs(uninterrupted_run(path), out)


def test_a_corrupted_episode_file_falls_back_to_the_previous_checkpoint(
    uninterrupted: Path, kernel_path: str, tmp_path: Path
) -> None:
    """One flipped byte in the newest episode file: ``checkpoint/`` names it, so resume falls
    back to ``checkpoint.prev/`` (which does not need it) with a one-line warning naming the
    file, recomputes that episode and ends equal to the uninterrupted run."""
    out = tmp_path / "run"
    killed = safe_pilco(*run_args(out), kill=MOMENTS["inside_a_rollout"], env=PATHS[kernel_path])
    assert killed.returncode == -9
    newest = max(int(r["episode"]) for r in read_metrics(out))
    episode = out / "episodes" / f"{newest:03d}.npz"
    data = bytearray(episode.read_bytes())
    data[len(data) // 2] ^= 0x01
    episode.write_bytes(bytes(data))
    resumed = safe_pilco("resume", str(out), env=PATHS[kernel_path])
    assert resumed.returncode == 0, resumed.stderr
    warning = [line for line in resumed.stderr.splitlines() if line]
    assert len(warning) == 1 and warning[0].startswith("safe-pilco: warning: "), resumed.stderr
    assert f"episodes/{newest:03d}.npz" in warning[0] and "checkpoint.prev" in warning[0]
    assert_identical_runs(uninterrupted, out)


def test_a_restored_model_is_the_fitted_one_bit_for_bit(uninterrupted: Path) -> None:
    """The checkpoint keeps the GP's unconstrained parameters: the restored model's
    hyperparameters equal the fitted ones exactly (they used to be stored as exp(log θ))."""
    from safe_pilco.experiment.loop import load_run

    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        loop = load_run(uninterrupted)
    saved = load_npz(uninterrupted / "checkpoint" / "model.npz")
    for name, value in loop.model.parameter_state().items():
        np.testing.assert_array_equal(value.numpy(), saved[name])


def test_ctrl_c_says_the_run_is_resumable_and_it_resumes_exactly(
    uninterrupted: Path, kernel_path: str, tmp_path: Path
) -> None:
    """SIGINT (Ctrl-C) inside a policy search: one line, exit 130, no traceback; the resumed
    run equals the uninterrupted one."""
    out = tmp_path / "run"
    spec = MOMENTS["inside_a_policy_search"] + ":SIGINT"
    interrupted = safe_pilco(*run_args(out), kill=spec, env=PATHS[kernel_path])
    assert interrupted.returncode == 130, interrupted.stderr
    assert interrupted.stderr.strip().splitlines() == [
        f"safe-pilco: interrupted; the run is saved and resumable: safe-pilco resume {out}"
    ]
    resumed = safe_pilco("resume", str(out), env=PATHS[kernel_path])
    assert resumed.returncode == 0, resumed.stderr
    assert_identical_runs(uninterrupted, out)
