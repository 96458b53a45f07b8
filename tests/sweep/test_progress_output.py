"""What a sweep shows while it runs: the members' episode lines on the console (not only in
their log files), their progress in the logs, and the board of members."""

from __future__ import annotations

import io
import time
from pathlib import Path

from _sweep_helpers import TINY

from safe_pilco import progress
from safe_pilco.sweep import run_sweep
from safe_pilco.sweep.backends import Task
from safe_pilco.sweep.driver import BOARD_COLUMNS, MemberOutput
from safe_pilco.sweep.spec import Member


def _append(path: Path, text: str) -> None:
    with open(path, "a") as fh:
        fh.write(text)


def test_member_output_passes_episode_lines_and_keeps_the_latest_line(tmp_path: Path) -> None:
    """Lines written after ``follow`` only; episode lines to ``say`` with the member's id, in
    order; indented progress lines, ``===`` markers and a traceback not; the board holds the
    latest line and the episodes of the member's checkpoint (none yet: 0)."""
    log = tmp_path / "m.log"
    log.write_text("episode 9: from an earlier attempt\n")
    task = Task(Member("m", (), 0), str(tmp_path / "m"), None, str(log))  # type: ignore[arg-type]
    said: list[str] = []
    board = progress.Board("sweep", BOARD_COLUMNS)
    output = MemberOutput(said.append, board, poll=0.01)
    try:
        output.follow(task, total=3)
        _append(log, "=== start pid 1\nepisode 0: random rollout\n")
        deadline = time.monotonic() + 10.0
        while not said and time.monotonic() < deadline:  # the thread reads it by itself
            time.sleep(0.01)
        assert said == ["m: episode 0: random rollout"]
        _append(log, "  GP fit: restart 1/1, evaluations 3 (10.0 s)\nepisode 1: model fit 1.0 s\n")
        _append(log, "Traceback (most recent call last):\n  File 'x'\nRuntimeError: boom\nhalf")
        output.release(task)
        assert said == ["m: episode 0: random rollout", "m: episode 1: model fit 1.0 s"]
        assert board.rows["m"]["latest"] == "RuntimeError: boom"  # "half" is not a line yet
        assert board.rows["m"]["episode"] == "0/3"
        _append(log, "episode 2: after release\n")
        time.sleep(0.05)
        assert len(said) == 2  # no longer followed
    finally:
        output.close()


def test_a_sweep_shows_its_members_episodes_and_board(tmp_path: Path, sweep_env: Path) -> None:
    """One tiny member in a worker process: its episode lines reach the driver's ``say``, its
    GP fit and policy search lines are in its log (indented), and a plain board summary says
    it is done."""
    root = tmp_path / "sweep"
    said: list[str] = []
    out = io.StringIO()
    with progress.reporting(progress.LineReporter(out, interval=0.001)):
        result = run_sweep(
            "linear-cars", root, seeds=[0], overrides=TINY, workers=1, threads=1, say=said.append
        )
    assert result.ok, [r["error"] for r in result.rows]
    member = result.rows[0]["member"]
    assert any(s.startswith(f"{member}: episode 0: random rollout") for s in said), said
    assert any(s.startswith(f"{member}: episode 1: model fit") for s in said), said
    assert not any(s.startswith(f"{member}:  ") for s in said)  # progress stays in the log
    ends = [s for s in said if s.startswith(f"{member}: done in ")]
    assert len(ends) == 1 and said.index(ends[0]) > max(
        i for i, s in enumerate(said) if s.startswith(f"{member}: episode ")
    )
    log = (root / "logs" / f"{member}.log").read_text().splitlines()
    assert any(s.startswith("  GP fit (n = 5, 4 outputs): done in ") for s in log), log
    assert any(s.startswith("  policy search: done in ") for s in log), log
    summaries = [s for s in out.getvalue().splitlines() if s.startswith(f"  sweep {root.name}: ")]
    assert summaries and summaries[-1].startswith(f"  sweep {root.name}: 1 done"), out.getvalue()
