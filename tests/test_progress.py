"""Tests of safe_pilco.progress: the reporters, their rate, silence by default, and what the
GP fit, the policy search and the ``safe-pilco`` command show."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost, progress
from safe_pilco.progress import LineReporter, LiveReporter, for_stream, reporting

DT = torch.float64
REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("single_thread")

#: The cheapest linear-cars run: one random rollout and one learned episode of 5 steps.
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


class FakeClock:
    """A clock that reads ``now`` (set by the test)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _lines(out: io.StringIO) -> list[str]:
    return out.getvalue().splitlines()


# ----------------------------------------------------------------------------- plain lines
def test_plain_lines_come_at_the_promised_rate_then_one_final_line() -> None:
    """One update a second for 95 s with a 10 s interval: nothing in the first 10 s, then a
    line at t = 10, 20, ..., 90 (9 lines, each at least 10 s after the one before), then the
    final line; every line indented."""
    clock, out = FakeClock(), io.StringIO()
    lines = LineReporter(out, interval=10.0, clock=clock)
    step = lines.task("policy search")
    for t in range(1, 96):
        clock.now = float(t)
        step.update(evaluations=t)
    step.finish(evaluations=95)
    got = _lines(out)
    assert len(got) == 9 + 1
    assert all(line.startswith("  policy search: ") for line in got)
    shown = [int(re.search(r"evaluations (\d+)", line).group(1)) for line in got[:-1]]
    assert shown == list(range(10, 100, 10))
    assert got[-1] == "  policy search: done in 1 min 35 s; evaluations 95"


def test_a_fast_task_prints_only_its_final_line_and_quiet_prints_nothing() -> None:
    clock, out = FakeClock(), io.StringIO()
    lines = LineReporter(out, interval=10.0, clock=clock)
    with lines.task("GP fit") as step:
        for k in range(100):  # many updates within 9.9 s: no line
            clock.now = k * 0.099
            step.update(evaluations=k)
        step.finish(log_evidence=-12.5)
        step.finish(log_evidence=0.0)  # a second finish is ignored
    assert _lines(out) == ["  GP fit: done in 9.8 s; log evidence -12.5"]
    with lines.task("kernel") as step:
        step.finish(quiet=True)
    assert len(_lines(out)) == 1


def test_a_task_left_by_an_exception_says_it_stopped() -> None:
    clock, out = FakeClock(), io.StringIO()
    lines = LineReporter(out, interval=10.0, clock=clock)
    with pytest.raises(KeyboardInterrupt), lines.task("policy search"):
        clock.now = 3.0
        raise KeyboardInterrupt
    assert _lines(out) == ["  policy search: stopped after 3.0 s (KeyboardInterrupt)"]


def test_heartbeat_lines_come_while_the_step_blocks_and_stop_when_it_ends() -> None:
    out = io.StringIO()
    lines = LineReporter(out, interval=0.02)
    step = lines.task("compiling the fused kernel", heartbeat=True)
    deadline = time.monotonic() + 10.0
    while len(_lines(out)) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    step.finish()
    assert len(_lines(out)) >= 3  # two heartbeats at least, and the final line
    assert all(
        re.fullmatch(r"  compiling the fused kernel: \(\d+\.\d s\)", s) for s in _lines(out)[:-1]
    )
    assert _lines(out)[-1].startswith("  compiling the fused kernel: done in ")
    count = len(_lines(out))
    time.sleep(0.1)  # five intervals: the heartbeat has stopped
    assert len(_lines(out)) == count


def test_board_summary_lines_at_the_rate_with_counts_per_status() -> None:
    clock, out = FakeClock(), io.StringIO()
    lines = LineReporter(out, interval=10.0, clock=clock)
    board = lines.board("sweep s", ("member", "status", "episode"))
    board.update("a", status="running", episode="1/3")
    board.update("b", status="pending", episode="0/3")
    assert _lines(out) == []  # within the first interval
    clock.now = 12.0
    board.update("a", episode="2/3")
    clock.now = 15.0
    board.update("b", status="running", episode="1/3")  # 3 s later: no line
    assert _lines(out) == ["  sweep s: 1 running, 1 pending; a: episode 2/3"]
    clock.now = 30.0
    board.update("a", status="done", episode="3/3")
    assert _lines(out)[-1] == "  sweep s: 1 done, 1 running; b: episode 1/3"
    board.close()  # the last line is the final state already: not written again
    assert len(_lines(out)) == 2


def test_board_close_writes_the_changes_the_rate_limit_held_back() -> None:
    clock, out = FakeClock(), io.StringIO()
    board = LineReporter(out, interval=10.0, clock=clock).board("sweep s", ("member", "status"))
    board.update("a", status="running")
    clock.now = 1.0
    board.update("a", status="done")  # within the interval: no line yet
    assert _lines(out) == []
    board.close()
    assert _lines(out) == ["  sweep s: 1 done"]


def test_interval_is_checked() -> None:
    with pytest.raises(ValueError, match="interval: expected a positive number of seconds"):
        LineReporter(io.StringIO(), interval=0)


# ------------------------------------------------------------------------------ choosing
def test_the_default_is_quiet_and_reporting_is_scoped_to_the_block() -> None:
    assert progress.reporter() is progress.QUIET
    mine = LineReporter(io.StringIO())
    seen_in_thread = []
    with reporting(mine):
        assert progress.reporter() is mine
        with reporting("off"):
            assert progress.reporter() is progress.QUIET
        assert progress.reporter() is mine
        thread = threading.Thread(target=lambda: seen_in_thread.append(progress.reporter()))
        thread.start()
        thread.join()
    assert progress.reporter() is progress.QUIET
    assert seen_in_thread == [progress.QUIET]  # a thread starts with the default


def test_for_stream_modes(monkeypatch: pytest.MonkeyPatch) -> None:
    stream = io.StringIO()
    assert isinstance(for_stream(stream, "auto"), LineReporter)  # not a terminal
    assert isinstance(for_stream(stream, "plain"), LineReporter)
    assert isinstance(for_stream(stream, "live"), LiveReporter)
    assert for_stream(stream, "off") is progress.QUIET

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setenv("TERM", "xterm")
    assert isinstance(for_stream(Terminal(), "auto"), LiveReporter)
    monkeypatch.setenv("TERM", "dumb")
    assert isinstance(for_stream(Terminal(), "auto"), LineReporter)
    with pytest.raises(ValueError, match="progress: expected 'auto', 'live', 'plain' or 'off'"):
        for_stream(stream, "loud")
    monkeypatch.setenv(progress.ENV_PROGRESS, "Plain")
    assert progress.mode_from_environment() == "plain"
    monkeypatch.setenv(progress.ENV_PROGRESS, "sometimes")
    with pytest.raises(ValueError, match="SAFE_PILCO_PROGRESS: expected"):
        progress.mode_from_environment()
    with pytest.raises(TypeError, match="reporting: expected a Reporter or a mode"):
        with reporting(3):  # type: ignore[arg-type]
            pass


def test_live_reporter_draws_a_line_and_leaves_the_final_line() -> None:
    from rich.console import Console

    out = io.StringIO()
    live = LiveReporter(Console(file=out, force_terminal=True, width=120))
    outer = live.task("policy search")
    inner = live.task("compiling the fused kernel", heartbeat=True)  # nested: one display
    outer.update(restart="1/1", evaluations=4, objective=2.5, best=2.25)
    inner.finish(quiet=True)
    assert live._progress is not None  # still open for the outer task
    outer.finish(evaluations=4, best_objective=2.25)
    assert live._progress is None  # no task open: the display is gone
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue())
    assert "policy search: done in" in text and "best objective 2.25" in text
    assert "compiling the fused kernel: done" not in text


def test_live_board_shows_the_members_table() -> None:
    from rich.console import Console

    out = io.StringIO()
    live = LiveReporter(Console(file=out, force_terminal=True, width=120))
    with live.board("sweep demo", ("member", "status", "episode")) as board:
        board.update("seed0", status="running", episode="1/4")
        board.update("seed0", status="done", episode="4/4")
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue())
    assert "sweep demo" in text
    assert re.search(r"seed0\s*│\s*done\s*│\s*4/4", text), text


# -------------------------------------------------------------------- the library's steps
def _problem(seed: int = 0) -> tuple[MGPR, PILCO]:
    """A GP fitted to a linear system's data (E = 3 inputs, D = 2 outputs) and its PILCO."""
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(25, 3, generator=gen, dtype=DT)
    Y = torch.stack([0.5 * X[:, 0] + 0.3 * X[:, 2], -0.4 * X[:, 1] + 0.2 * X[:, 2]], -1)
    Y = Y + 0.05 * torch.randn(Y.shape, generator=gen, dtype=DT)
    model = MGPR(X, Y)
    controller = LinearController(2, 1, generator=torch.Generator().manual_seed(seed))
    cost = SaturatingCost(torch.zeros(2, dtype=DT), torch.tensor([1.0, 1.0], dtype=DT))
    m0, S0 = torch.tensor([0.8, -0.5], dtype=DT), 0.05 * torch.eye(2, dtype=DT)
    return model, PILCO(model, controller, cost, 5, m0, S0)


def test_library_calls_are_silent_by_default(capsys: pytest.CaptureFixture[str]) -> None:
    model, pilco = _problem()
    model.fit(restarts=2, maxiter=10, seed=0)
    pilco.optimize_policy(maxiter=5, restarts=2, seed=0)
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def _number(line: str, name: str) -> float:
    return float(re.search(rf"{name} (-?[0-9.e+-]+|inf)", line).group(1))


def test_fit_and_search_report_the_values_they_return(monkeypatch: pytest.MonkeyPatch) -> None:
    """The final lines show the returned log evidence, best objective and evaluations (counted
    independently, from the optimiser's own runs); progress lines (a line per evaluation with
    this clock) show a best objective that never rises and ends at the returned one."""
    import safe_pilco.models.mgpr as mgpr_module
    import safe_pilco.pilco as pilco_module

    runs: dict[str, list[int]] = {"fit": [], "search": []}

    def counted(module, key):
        real = module.minimize_lbfgs

        def wrapper(*args, **kwargs):
            run = real(*args, **kwargs)
            runs[key].append(run.evaluations)
            return run

        monkeypatch.setattr(module, "minimize_lbfgs", wrapper)

    counted(mgpr_module, "fit")
    counted(pilco_module, "search")
    ticks = iter(range(0, 10**9, 11))  # every reading 11 s later: a line at each update
    out = io.StringIO()
    model, pilco = _problem()
    with reporting(LineReporter(out, interval=10.0, clock=lambda: float(next(ticks)))):
        fit = model.fit(restarts=2, maxiter=15, seed=0)
        search = pilco.optimize_policy(maxiter=8, restarts=2, seed=0)
    lines = _lines(out)
    fit_lines = [s for s in lines if s.startswith("  GP fit (n = 25, 2 outputs): ")]
    search_lines = [s for s in lines if s.startswith("  policy search: ")]
    assert len(fit_lines) + len(search_lines) == len(lines)
    fit_final, search_final = fit_lines[-1], search_lines[-1]
    assert "done in" in fit_final and "done in" in search_final
    assert _number(fit_final, "log evidence") == pytest.approx(
        float(fit.log_marginal_likelihood.sum()), rel=1e-5
    )
    assert _number(fit_final, "evaluations") == sum(runs["fit"])
    assert len(fit_lines) - 1 == sum(runs["fit"])  # one progress line per evaluation
    assert _number(search_final, "best objective") == pytest.approx(search.expected_cost, rel=1e-5)
    assert _number(search_final, "evaluations") == search.evaluations == sum(runs["search"])
    best = [_number(s, "best") for s in search_lines[:-1]]
    assert best == sorted(best, reverse=True)
    assert best[-1] == pytest.approx(search.expected_cost, rel=1e-5)
    assert {re.search(r"restart (\d/\d)", s).group(1) for s in search_lines[:-1]} == {"1/2", "2/2"}
    # every progress line of the fit also shows -log evidence at that evaluation
    assert all(re.search(r"neg log evidence (-?\d|inf)", s) for s in fit_lines[:-1])


# ------------------------------------------------------------------------------- the command
def test_the_command_shows_fit_and_search_lines_in_a_log(tmp_path: Path) -> None:
    """``safe-pilco run`` with its output in a file (not a terminal): plain progress lines of
    the GP fit and the policy search, indented under the episode lines, and the times of
    every step of an episode."""
    env = {**os.environ, "SAFE_PILCO_NO_FUSED": "1", "OMP_NUM_THREADS": "1"}
    env.pop(progress.ENV_PROGRESS, None)
    argv = ["run", "linear-cars", "--out", str(tmp_path / "run")]
    argv += [a for o in [*TINY, "threads=1"] for a in ("--set", o)]
    done = subprocess.run(
        [sys.executable, "-m", "safe_pilco.cli", *argv],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    fit = [s for s in lines if s.startswith("  GP fit (n = 5, 4 outputs): done in ")]
    search = [s for s in lines if s.startswith("  policy search: done in ")]
    assert len(fit) == 1 and len(search) == 1, done.stdout
    assert re.search(r"evaluations [1-9]\d*, log evidence -?\d", fit[0])
    assert re.search(r"evaluations [1-9]\d*, best objective \d", search[0])
    episode = next(s for s in lines if s.startswith("episode 1: "))
    assert lines.index(fit[0]) < lines.index(search[0]) < lines.index(episode)
    for step in ("model fit", "policy search", "prediction and rollout"):
        assert re.search(rf"{step} \d+\.\d s", episode), episode
    assert re.search(r"episode 0: random rollout, 5 steps in \d+\.\d s", done.stdout)
    assert re.search(r"^wall time of this command: \d", done.stdout, re.M)


def test_the_command_with_progress_off_shows_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from safe_pilco.cli import main

    monkeypatch.setenv("SAFE_PILCO_NO_FUSED", "1")
    argv = ["--progress", "off", "run", "linear-cars", "--out", str(tmp_path / "run")]
    argv += [a for o in [*TINY, "threads=1"] for a in ("--set", o)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "episode 1: model fit" in out
    assert "GP fit" not in out and "policy search:" not in out
    monkeypatch.setenv(progress.ENV_PROGRESS, "noisy")
    assert main(["list"]) == 2
    assert "SAFE_PILCO_PROGRESS: expected" in capsys.readouterr().err


# ---------------------------------------------------------------------------- kernel build
@pytest.mark.parametrize("announced", [False, True], ids=["library", "load_announced"])
def test_the_kernel_build_shows_its_compile_and_its_wait(tmp_path: Path, announced: bool) -> None:
    """The build's two waits as heartbeat tasks (fake compiler, the real lock): while another
    holder has the lock, ``waiting for process 4242's build ...`` lines; while compiling,
    ``compiling the fused kernel`` lines; each ends with ``done in`` unless ``say`` is given
    (``load_announced`` then says how long it took)."""
    import contextvars
    import fcntl

    from safe_pilco.moments import fused

    build_dir = tmp_path / "root" / "ext_p"
    out, said, result = io.StringIO(), [], []

    def compile_fn(folder: Path) -> None:
        deadline = time.monotonic() + 10.0
        while "compiling the fused kernel: (" not in out.getvalue():  # a heartbeat or two
            assert time.monotonic() < deadline, out.getvalue()
            time.sleep(0.01)
        (folder / "ext_p.so").write_text("built")

    def build() -> None:
        say = said.append if announced else None
        result.append(fused._build_locked(build_dir, compile_fn, Path.read_text, say))

    lock = fused._lock_path(build_dir)
    lock.parent.mkdir(parents=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # "another process" (another open file description)
        os.write(fd, b"4242\n")
        with reporting(LineReporter(out, interval=0.02)):
            context = contextvars.copy_context()  # the thread runs with this reporter
        thread = threading.Thread(target=context.run, args=(build,), daemon=True)
        thread.start()
        deadline = time.monotonic() + 10.0
        while "waiting for process 4242's build" not in out.getvalue():
            assert time.monotonic() < deadline, out.getvalue()
            time.sleep(0.01)
    finally:
        os.close(fd)  # releases the lock: the thread builds
    thread.join(20)
    assert result == ["built"]
    lines = _lines(out)
    waits = [s for s in lines if s.startswith("  waiting for process 4242's build of the fused")]
    compiles = [s for s in lines if s.startswith("  compiling the fused kernel: ")]
    assert waits and compiles and lines == waits + compiles  # the wait, then the compile
    finals = [s for s in lines if ": done in " in s]
    assert len(finals) == (0 if announced else 2)
    told = [
        f"waiting for process 4242 to finish building the fused kernel in {build_dir}",
        "process 4242 left no finished build; building it here",
    ]
    assert said == (told if announced else [])
