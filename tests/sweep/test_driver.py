"""Running a sweep: the folder's checks, bad arguments, and resuming a sweep killed mid-way."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _sweep_helpers import TEST_ENV_ID, TINY, quiet

from safe_pilco.cli import main
from safe_pilco.experiment.run_directory import read_metrics
from safe_pilco.sweep import SweepError, episodes_done, read_index, run_sweep


def test_a_different_sweep_in_the_same_folder_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "s"
    # every member invalid (horizon = 0): recorded as failed without starting any process
    result = run_sweep(
        "linear-cars", root, seeds=[0], grid=[("horizon", ["0"])], workers=1, say=quiet
    )
    assert not result.ok and result.ran == []
    (row,) = read_index(root)
    assert row["status"] == "failed" and "horizon" in row["error"]
    with pytest.raises(SweepError, match=r"different sweep.*seeds"):
        run_sweep("linear-cars", root, seeds=[0, 1], grid=[("horizon", ["0"])], say=quiet)
    with pytest.raises(SweepError, match=r"different sweep.*overrides"):
        run_sweep(
            "linear-cars",
            root,
            seeds=[0],
            grid=[("horizon", ["0"])],
            overrides=["iterations=1"],
            say=quiet,
        )
    # threads are not part of the sweep: another --threads or --set threads is the same sweep
    again = run_sweep(
        "linear-cars",
        root,
        seeds=[0],
        grid=[("horizon", ["0"])],
        overrides=["threads=3"],
        threads=1,
        say=quiet,
    )
    assert again.count("failed") == 1
    other = tmp_path / "runs"
    (other / "something").mkdir(parents=True)
    with pytest.raises(SweepError, match="not a sweep folder"):
        run_sweep("linear-cars", other, seeds=[0], say=quiet)


def test_two_drivers_on_one_folder_are_refused(tmp_path: Path) -> None:
    root = tmp_path / "s"
    root.mkdir()
    with open(root / ".sweep.lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(SweepError, match="another sweep is running"):
            run_sweep("linear-cars", root, seeds=[0], say=quiet)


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
            run_sweep("linear-cars", tmp_path / "x", **{"say": quiet, **kwargs})
    assert main(["sweep", "linear-cars", "--seeds", "2-1", "--out", str(tmp_path / "y")]) == 2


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
    result = run_sweep("linear-cars", root, seeds=[0, 1], overrides=overrides, workers=1, say=quiet)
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
