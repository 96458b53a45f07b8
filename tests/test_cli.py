"""The ``safe-pilco`` command line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from safe_pilco.cli import build_parser, main


def test_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    assert "demo" in capsys.readouterr().out


def test_unknown_command_is_an_error() -> None:
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["no-such-command"])
    assert exit_info.value.code == 2


def test_console_script_runs_as_module() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "safe_pilco.cli", "demo", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--iterations" in out.stdout


def test_demo_learns_something() -> None:
    from safe_pilco.demo import run_demo

    episodes = run_demo(seed=0, horizon=15, random_rollouts=2, iterations=1, verbose=False)
    assert [e.kind for e in episodes] == ["random", "random", "learned"]
    learned = episodes[-1]
    assert learned.predicted_cost is not None
    # The learned controller drives the mass towards the target: it ends nearer than the start.
    assert abs(learned.final_position - 1.0) < abs(-1.0 - 1.0)


def test_demo_loads_the_kernel_with_announcement_before_its_first_policy_search(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from safe_pilco.demo import run_demo
    from safe_pilco.moments import fused
    from safe_pilco.pilco import PILCO

    events: list[str] = []
    real_load, real_search = fused.load_announced, PILCO.optimize_policy

    def announced(say):
        events.append("load")
        say("kernel ready")
        return real_load(say)

    def search(self, *args, **kwargs):
        events.append("search")
        return real_search(self, *args, **kwargs)

    monkeypatch.setattr(fused, "load_announced", announced)
    monkeypatch.setattr(PILCO, "optimize_policy", search)
    run_demo(seed=0, horizon=10, random_rollouts=1, iterations=1, verbose=True)
    assert events == ["load", "search"]
    assert "kernel ready" in capsys.readouterr().out
    events.clear()
    run_demo(seed=0, horizon=10, random_rollouts=1, iterations=0, verbose=False)
    assert events == []  # nothing to learn: nothing loaded


def test_list_shows_every_builtin_experiment(capsys: pytest.CaptureFixture[str]) -> None:
    from safe_pilco.experiment.config import list_experiments

    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in list_experiments():
        assert name in out


def test_run_help_and_config_errors(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "--set" in capsys.readouterr().out
    assert main(["run", "mountain-car", "--out", str(tmp_path / "r"), "--set", "horizon=0"]) == 2
    assert "horizon" in capsys.readouterr().err
    assert main(["resume", str(tmp_path / "nothing-here")]) == 2
    assert "not a run directory" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["../../escaped", "/tmp/escaped-abs", "..", "a/b"])
def test_a_malicious_run_name_cannot_write_outside_runs(
    name: str, tmp_path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    work = tmp_path / "work" / "deep"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    config = tmp_path / "evil.toml"
    config.write_text(
        f'name = "{name}"\nenv = "SafePilco/MountainCarFixedStart-v0"\n'
        "horizon = 3\niterations = 0\n"
        "[initial_state]\nmean = [-0.5, 0.0]\nstd = [0.05, 0.005]\n"
        "[cost]\ntarget = [0.5, 0.0]\nweights = [8.0, 0.0]\n"
    )
    before = sorted(p for p in tmp_path.rglob("*"))
    assert main(["run", str(config)]) == 2
    assert "configuration error: name:" in capsys.readouterr().err
    assert sorted(p for p in tmp_path.rglob("*")) == before
    assert not Path("/tmp/escaped-abs-seed0").exists()


# ------------------------------------------------------------------ run directories and errors
#: A short linear-cars run (2 random + 1 learned episode).
SHORT = [
    *("--set", "horizon=6", "--set", "random_rollouts=2", "--set", "iterations=1"),
    *("--set", "controller.num_basis=5", "--set", "policy.maxiter=5", "--set", "threads=1"),
    *("--set", "policy.initial_restarts=1", "--set", "model.maxiter=20"),
]


def _cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "safe_pilco.cli", *args],
        capture_output=True,
        text=True,
        timeout=600,
        **kwargs,
    )


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("short") / "run"
    proc = _cli("run", "linear-cars", "--seed", "3", "--out", str(out), *SHORT)
    assert proc.returncode == 0, proc.stderr
    return out


def test_another_experiment_into_an_existing_run_is_refused_and_changes_nothing(
    short_run: Path,
) -> None:
    before = _snapshot(short_run)
    proc = _cli(
        "run", "linear-cars-unsafe", "--seed", "7", "--out", str(short_run), *SHORT,
        "--set", "horizon=5",
    )  # fmt: skip
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    assert "name is 'linear-cars', not 'linear-cars-unsafe'" in line
    assert f"safe-pilco resume {short_run}" in line
    assert _snapshot(short_run) == before


@pytest.mark.parametrize(
    ("change", "key", "saved", "given"),
    [
        (["--seed", "4"], "seed", "3", "4"),
        (["--set", "policy.maxiter=6"], "policy.maxiter", "5", "6"),
    ],
)
def test_the_same_experiment_with_another_setting_is_refused(
    short_run: Path, change: list[str], key: str, saved: str, given: str
) -> None:
    before = _snapshot(short_run)
    args = ["run", "linear-cars", "--seed", "3", "--out", str(short_run), *SHORT, *change]
    proc = _cli(*args)
    assert proc.returncode == 2
    assert f"whose {key} is {saved}, not {given}" in _one_line(proc.stderr)
    assert _snapshot(short_run) == before


def test_the_same_run_again_continues_it(short_run: Path) -> None:
    """Equal configuration: the finished run is continued (nothing left to do) and unchanged."""
    before = _snapshot(short_run)
    proc = _cli("run", "linear-cars", "--seed", "3", "--out", str(short_run), *SHORT)
    assert proc.returncode == 0, proc.stderr
    after = _snapshot(short_run)
    assert after.keys() == before.keys()
    assert after["checkpoint/state.json"] == before["checkpoint/state.json"]


def test_a_second_process_on_a_run_directory_is_refused_and_touches_nothing(
    tmp_path: Path,
) -> None:
    import os
    import signal
    import time

    out = tmp_path / "run"
    first = subprocess.Popen(
        [sys.executable, "-m", "safe_pilco.cli", "run", "linear-cars", "--out", str(out), *SHORT],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lock = out / "owner.lock"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and first.poll() is None:
            if lock.exists() and lock.read_text().strip() == str(first.pid):
                break
            time.sleep(0.02)
        os.kill(first.pid, signal.SIGSTOP)  # the owner is alive but does nothing meanwhile
        before = _snapshot(out)
        second = _cli("run", "linear-cars", "--out", str(out), *SHORT)
        resume = _cli("resume", str(out))
        assert _snapshot(out) == before
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert first.wait(timeout=600) == 0, first.stderr.read()
    for proc in (second, resume):
        assert proc.returncode == 2
        line = _one_line(proc.stderr)
        assert f"{out}: in use by another safe-pilco process (pid {first.pid})" in line


def test_two_processes_started_together_one_runs_and_one_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "safe_pilco.cli", "run", "linear-cars", "--out", str(out), *SHORT]
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    results = [(p.wait(timeout=600), *p.communicate()) for p in procs]
    assert sorted(r[0] for r in results) == [0, 2], results
    refused = next(r for r in results if r[0] == 2)
    assert "in use by another safe-pilco process" in _one_line(refused[2])
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 3


@pytest.mark.parametrize("case", ["existing_file", "under_a_file", "foreign_folder"])
def test_unusable_out_is_one_line(case: str, tmp_path: Path) -> None:
    target = tmp_path / "x"
    if case == "existing_file":
        target.write_text("precious")
        expected = "exists and is not a directory"
    elif case == "under_a_file":
        (tmp_path / "file").write_text("precious")
        target = tmp_path / "file" / "run"
        expected = "cannot create the run directory"
    else:
        target.mkdir()
        (target / "notes.txt").write_text("precious")
        expected = "not empty and not a run directory"
    before = _snapshot(tmp_path)
    proc = _cli("run", "linear-cars", "--out", str(target), *SHORT)
    assert proc.returncode == 2
    assert expected in _one_line(proc.stderr)
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["demo", "--iterations", "0"], "--iterations: expected an integer >= 1, got 0"),
        (["demo", "--iterations", "-1"], "--iterations: expected an integer >= 1, got -1"),
        (["demo", "--threads", "0"], "--threads: expected an integer >= 1, got 0"),
    ],
)
def test_bad_demo_arguments_are_usage_errors(args: list[str], message: str) -> None:
    proc = _cli(*args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert message in proc.stderr


def test_both_checkpoint_generations_corrupt_is_one_line_and_debug_shows_the_traceback(
    short_run: Path, tmp_path: Path
) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(short_run, run)
    for folder in ("checkpoint", "checkpoint.prev"):
        (run / folder / "state.json").write_bytes(b"junk")
    proc = _cli("resume", str(run))
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    assert line.startswith("safe-pilco: error: no usable checkpoint")
    assert "checkpoint/state.json" in line and "checkpoint.prev/state.json" in line
    debug = _cli("--debug", "resume", str(run))
    assert debug.returncode == 2 and "Traceback" in debug.stderr
    import os

    env = {**os.environ, "SAFE_PILCO_DEBUG": "1"}
    assert "Traceback" in _cli("resume", str(run), env=env).stderr


def test_a_non_utf8_toml_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "caf\xe9"\n')
    proc = _cli("run", str(bad), "--out", str(tmp_path / "r"))
    assert proc.returncode == 2
    assert "bad.toml" in _one_line(proc.stderr)
