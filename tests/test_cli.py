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
    from safe_pilco.experiments import list_experiments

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
