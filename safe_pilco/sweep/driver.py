"""Running a sweep: :func:`run_sweep` checks the folder, works out which members are left and
hands them to a backend, keeping ``DIR/sweep.csv`` up to date.

Resumption: a member whose checkpoint holds all its episodes is *done* and is never run again; any
other member is (re)started with :func:`safe_pilco.experiment.loop.run_experiment`, which
continues from its checkpoint. A member that raises is recorded as *failed* with the tail of its
traceback and the other members go on; failed members are retried when the sweep is run again.
One driver at a time per folder (an ``flock`` on ``DIR/.sweep.lock``); a folder that holds another
sweep's ``sweep.json`` is refused.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


@dataclass
class SweepResult:
    """The outcome of :func:`run_sweep`: one row per member (the rows of ``sweep.csv``)."""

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
        if episodes_done(path) >= total_episodes(config):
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

    def finished(task: Task, result: dict[str, Any]) -> None:
        row = rows[task.member.id]
        row.update(result)
        row.update(run_metrics(Path(task.run_dir)))
        write()
        say(
            f"{task.member.id}: {row['status']}"
            + (f" ({row['error'].splitlines()[-1]})" if row["error"] else "")
        )

    skipped = len(rows) - len(tasks)
    say(
        f"sweep {root}: {len(rows)} members, {skipped} done or invalid, {len(tasks)} to run on "
        f"{backend} with {workers} worker(s) × {threads} thread(s)"
    )
    write()
    try:
        if tasks:
            if backend == "local":
                local_backend(tasks, workers, started, finished, say)
            else:
                ray_backend(tasks, workers, threads, address, started, finished, say)
    finally:
        for row in rows.values():
            if row["status"] == "running":  # interrupted: resumed by the next run
                row["status"] = "pending"
        write()
    result = SweepResult(root, list(rows.values()), [t.member.id for t in tasks])
    say(
        f"sweep {root}: {result.count('done')} done, {result.count('failed')} failed, "
        f"{result.count('pending')} pending (index: {root / INDEX_FILE})"
    )
    return result
