"""Running a sweep: :func:`run_sweep` checks the folder, works out which members are left and
hands them to a backend, keeping ``DIR/sweep.csv`` up to date.

Resumption: a member whose checkpoint holds all its episodes is *done* and is never run again; any
other member is (re)started with :func:`safe_pilco.experiment.loop.run_experiment`, which
continues from its checkpoint. A member that raises is recorded as *failed* with the tail of its
traceback and the other members go on; failed members are retried when the sweep is run again.
One driver at a time per folder (an ``flock`` on ``DIR/.sweep.lock``); a folder that holds another
sweep's ``sweep.json`` is refused.

What the console shows: each member writes its progress to ``DIR/logs/ID.log`` (its episode
lines, and indented progress lines of its GP fits and policy searches every ~10 s); the driver
follows the logs of the running members (:class:`MemberOutput`) and passes their episode lines
to ``say`` as ``ID: episode 3: ...``. Under a reporter (:mod:`safe_pilco.progress`; the
``safe-pilco sweep`` command sets one) the members are also a board: a live table on a terminal
(member, status, episode, time, the member's latest line), a summary line every ~10 s otherwise.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import progress
from ..experiment.config import ConfigError
from ..experiment.run_directory import atomic_write_text
from .backends import BACKENDS, Say, Task, cores, local_backend, ray_backend
from .spec import (
    SPEC_FILE,
    SweepError,
    SweepSpec,
    make_spec,
    member_config,
    member_dir,
    spec_differences,
)
from .status import (
    INDEX_FILE,
    LOG_DIR,
    as_int,
    episodes_done,
    index_csv,
    read_index,
    run_metrics,
    total_episodes,
)

#: The driver's lock file in the sweep folder (one driver per folder).
LOCK_FILE = ".sweep.lock"


@contextmanager
def _driver_lock(root: Path) -> Iterator[None]:
    import fcntl

    with open(root / LOCK_FILE, "a+") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            raise SweepError(
                f"{root}: another sweep is running in this folder ({fh.read().strip()})"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        yield


def _check_or_write_spec(root: Path, spec: SweepSpec) -> None:
    path = root / SPEC_FILE
    if path.exists():
        try:
            old = SweepSpec.from_json(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError) as exc:
            raise SweepError(f"{path}: not a readable sweep specification ({exc})") from exc
        diff = spec_differences(old, spec)
        if diff:
            raise SweepError(
                f"{root}: holds a different sweep (it differs in {', '.join(diff)}; stored in "
                f"{path}); use another --out folder or run the stored sweep"
            )
        return
    others = [p.name for p in root.iterdir() if p.name not in (LOCK_FILE,)]
    if others:
        raise SweepError(
            f"{root}: not empty and not a sweep folder (no {SPEC_FILE}; found {sorted(others)[:5]})"
        )
    atomic_write_text(path, json.dumps(spec.to_json(), indent=1) + "\n")


#: The columns of the members' board (:meth:`safe_pilco.progress.Reporter.board`).
BOARD_COLUMNS = ("member", "status", "episode", "time", "latest")


class MemberOutput:
    """Follows the log files of the running members (in a thread, every ``poll`` seconds).

    A member's lines written after :meth:`follow` are read as they come: a line at the start
    of the line (the loop's episode lines) goes to ``say`` as ``ID: LINE``; every line but the
    ``===`` markers becomes the member's ``latest`` cell on ``board``, whose ``episode`` cell
    (``done/total`` from the member's checkpoint) and ``time`` cell are refreshed too. Indented
    lines (progress of a fit or a search) and a traceback (reported by the driver when the member
    fails) are not passed to ``say``. :meth:`release` reads what is left of a member's log
    before the driver reports its end, so its lines come first.

    Example:
        >>> import os, tempfile
        >>> from safe_pilco import progress
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.sweep.backends import Task
        >>> from safe_pilco.sweep.spec import Member
        >>> said, board = [], progress.Board("sweep", ["member", "status", "episode", "time", "latest"])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     task = Task(Member("seed0", (), 0), os.path.join(d, "seed0"), load_experiment("linear-cars"),
        ...                 os.path.join(d, "seed0.log"))
        ...     _ = open(task.log_path, "w").write("an earlier attempt\\n")  # not shown: before follow()
        ...     output = MemberOutput(said.append, board)
        ...     output.follow(task, total=11)
        ...     with open(task.log_path, "a") as log:
        ...         _ = log.write("=== start\\nepisode 0: random rollout\\n  GP fit: restart 1\\n")
        ...     output.release(task)
        ...     output.close()
        >>> said  # episode lines only; markers and indented progress lines are not passed on
        ['seed0: episode 0: random rollout']
        >>> board.rows["seed0"]["episode"], board.rows["seed0"]["latest"]  # no checkpoint yet
        ('0/11', 'GP fit: restart 1')
    """

    def __init__(self, say: Say, board: progress.Board, poll: float = 0.5) -> None:
        self.say = say
        self.board = board
        self.poll = poll
        self._lock = threading.Lock()
        self._members: dict[str, dict[str, Any]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="sweep-member-logs")
        self._thread.start()

    def follow(self, task: Task, total: int) -> None:
        """Start following ``task``'s log from its current end (a retry's log holds the earlier
        attempts)."""
        log = Path(task.log_path)
        offset = log.stat().st_size if log.exists() else 0
        with self._lock:
            self._members[task.member.id] = {
                "task": task,
                "total": total,
                "offset": offset,
                "partial": "",
                "traceback": False,
                "start": time.monotonic(),
            }

    def release(self, task: Task) -> None:
        """Read the rest of ``task``'s log and stop following it."""
        with self._lock:
            state = self._members.pop(task.member.id, None)
            if state is not None:
                self._read(state)

    def close(self) -> None:
        """Stop the thread (after a last read of every member still followed)."""
        self._stop.set()
        self._thread.join()
        with self._lock:
            for state in self._members.values():
                self._read(state)
            self._members.clear()

    def _run(self) -> None:
        while not self._stop.wait(self.poll):
            with self._lock:
                for state in self._members.values():
                    self._read(state)

    def _read(self, state: dict[str, Any]) -> None:
        task: Task = state["task"]
        key = task.member.id
        try:
            with open(task.log_path, "rb") as fh:
                fh.seek(state["offset"])
                data = fh.read()
        except FileNotFoundError:
            data = b""
        state["offset"] += len(data)
        text = state["partial"] + data.decode(errors="replace")
        *lines, state["partial"] = text.split("\n")
        latest = None
        for line in lines:
            if not line.strip() or line.startswith("==="):
                continue
            latest = line.strip()
            if line.startswith("Traceback"):
                state["traceback"] = True
            if not (state["traceback"] or line[0].isspace()):
                self.say(f"{key}: {line}")
        cells: dict[str, object] = {
            "episode": f"{episodes_done(Path(task.run_dir))}/{state['total']}",
            "time": progress.duration(time.monotonic() - state["start"]),
        }
        if latest is not None:
            cells["latest"] = latest
        self.board.update(key, **cells)


@dataclass
class SweepResult:
    """The outcome of :func:`run_sweep`: one row per member (the rows of ``sweep.csv``).

    Example:
        >>> from pathlib import Path
        >>> result = SweepResult(Path("sweep"), [{"status": "done"}, {"status": "failed"}], ran=["b"])
        >>> result.count("done"), result.count("pending"), result.ok
        (1, 0, False)
    """

    root: Path
    rows: list[dict[str, Any]]
    ran: list[str]

    def count(self, status: str) -> int:
        """Members with this ``status`` (``done``, ``failed``, ``pending``)."""
        return sum(r["status"] == status for r in self.rows)

    @property
    def ok(self) -> bool:
        """Every member is done."""
        return all(r["status"] == "done" for r in self.rows)


def run_sweep(
    experiment: str,
    out: Path | str,
    *,
    seeds: Sequence[int] = (0,),
    grid: Sequence[tuple[str, Sequence[str]]] = (),
    overrides: Sequence[str] = (),
    workers: int = 1,
    threads: int | None = None,
    backend: str = "local",
    address: str | None = None,
    say: Say = print,
) -> SweepResult:
    """Run (or continue) the sweep ``experiment × grid × seeds`` in the folder ``out``.

    ``threads`` (default ``max(1, cores() // workers)``) replaces every member's ``threads``.
    Members already done are skipped; the others run on ``backend`` (``"local"`` or ``"ray"``,
    ``address`` = an existing Ray cluster). ``DIR/sweep.csv`` is rewritten atomically whenever a
    member starts or ends. Returns every member's row; failures are in the rows, not raised.

    Example:
        >>> import tempfile
        >>> said = []
        >>> overrides = ["horizon=3", "random_rollouts=1", "iterations=0"]
        >>> with tempfile.TemporaryDirectory() as d:  # two members in one worker process (~3 s)
        ...     first = run_sweep("linear-cars", d, seeds=[0, 1], overrides=overrides, threads=1, say=said.append)
        ...     again = run_sweep("linear-cars", d, seeds=[0, 1], overrides=overrides, threads=1, say=said.append)
        >>> first.ok, first.ran, [row["member"] for row in first.rows]
        (True, ['seed0', 'seed1'], ['seed0', 'seed1'])
        >>> again.ok, again.ran  # both done: nothing is run again
        (True, [])
        >>> run_sweep("linear-cars", "unused", workers=0)
        Traceback (most recent call last):
        ...
        safe_pilco.sweep.spec.SweepError: --workers: expected an integer >= 1, got 0
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise SweepError(f"--workers: expected an integer >= 1, got {workers!r}")
    if backend not in BACKENDS:
        raise SweepError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if address and backend != "ray":
        raise SweepError("--address: only used with --backend ray")
    if threads is None:
        threads = max(1, cores() // workers)
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise SweepError(f"--threads: expected an integer >= 1, got {threads!r}")
    spec = make_spec(experiment, seeds, grid, overrides)
    root = Path(out).absolute()  # workers (Ray's included) may run in another directory
    root.mkdir(parents=True, exist_ok=True)
    with _driver_lock(root):
        _check_or_write_spec(root, spec)
        return _drive(spec, root, workers, threads, backend, address, say)


def _drive(
    spec: SweepSpec,
    root: Path,
    workers: int,
    threads: int,
    backend: str,
    address: str | None,
    say: Say,
) -> SweepResult:
    grid_keys = [k for k, _ in spec.grid]
    previous = {r["member"]: r for r in read_index(root)}
    rows: dict[str, dict[str, Any]] = {}
    tasks: list[Task] = []
    episodes: dict[str, tuple[int, int]] = {}  # member: (episodes done, total)
    for member in spec.members():
        path = member_dir(root, member)
        old = previous.get(member.id, {})
        row: dict[str, Any] = {
            "member": member.id,
            **dict(member.params),
            "seed": member.seed,
            "status": "pending",
            "attempts": as_int(old.get("attempts")),
            "error": "",
        }
        rows[member.id] = row
        try:
            config = member_config(spec, member, threads)
        except ConfigError as exc:
            row.update(status="failed", error=f"configuration: {exc}")
            continue
        episodes[member.id] = (episodes_done(path), total_episodes(config))
        if episodes[member.id][0] >= episodes[member.id][1]:
            row.update(status="done", wall_seconds=old.get("wall_seconds", ""))
            row.update(run_metrics(path))
            continue
        tasks.append(Task(member, str(path), config, str(root / LOG_DIR / f"{member.id}.log")))

    def write() -> None:
        atomic_write_text(root / INDEX_FILE, index_csv(list(rows.values()), grid_keys))

    def started(task: Task) -> None:
        row = rows[task.member.id]
        row.update(status="running", error="", attempts=row["attempts"] + 1)
        write()
        board.update(task.member.id, status="running", latest="started")
        output.follow(task, episodes[task.member.id][1])

    def finished(task: Task, result: dict[str, Any]) -> None:
        output.release(task)  # the member's last lines first
        row = rows[task.member.id]
        row.update(result)
        row.update(run_metrics(Path(task.run_dir)))
        write()
        error = row["error"].splitlines()[-1] if row["error"] else ""
        seconds = result.get("wall_seconds")
        took = f" in {progress.duration(float(seconds))}" if seconds not in (None, "") else ""
        say(f"{task.member.id}: {row['status']}{took}" + (f" ({error})" if error else ""))
        cells = {"time": progress.duration(float(seconds))} if took else {}
        board.update(task.member.id, status=row["status"], latest=error or row["status"], **cells)

    skipped = len(rows) - len(tasks)
    say(
        f"sweep {root}: {len(rows)} members, {skipped} done or invalid, {len(tasks)} to run on "
        f"{backend} with {workers} worker(s) × {threads} thread(s)"
    )
    write()
    board = progress.reporter().board(f"sweep {root.name}", BOARD_COLUMNS)
    for member_id, row in rows.items():
        done, total = episodes.get(member_id, (0, 0))
        board.update(
            member_id,
            status=row["status"],
            episode=f"{done}/{total}" if total else "",
            latest=row["error"].splitlines()[-1] if row["error"] else "",
        )
    output = MemberOutput(say, board)
    try:
        if tasks:
            if backend == "local":
                local_backend(tasks, workers, started, finished, say)
            else:
                ray_backend(tasks, workers, threads, address, started, finished, say)
    finally:
        output.close()
        for row in rows.values():
            if row["status"] == "running":  # interrupted: resumed by the next run
                row["status"] = "pending"
                board.update(row["member"], status="pending", latest="interrupted")
        write()
        board.close()
    result = SweepResult(root, list(rows.values()), [t.member.id for t in tasks])
    say(
        f"sweep {root}: {result.count('done')} done, {result.count('failed')} failed, "
        f"{result.count('pending')} pending (index: {root / INDEX_FILE})"
    )
    return result
