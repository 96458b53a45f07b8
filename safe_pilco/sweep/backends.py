"""Where a sweep's members run: a local process pool or Ray, each member in :func:`execute_member`.

* ``local``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes started
  with ``spawn`` (never the driver's process; a worker runs its members one after another, so
  torch is imported once per worker, not once per member). Workers exit when the driver dies.
* ``ray``: one Ray task per member (``num_cpus = threads``), ``workers`` tasks in flight. With
  ``address`` the driver connects to that cluster, without it Ray starts a local one. The task
  writes the member's run directory itself, so the sweep folder must be on storage shared by
  every node at the same path; the task returns the member's result and the driver alone writes
  ``sweep.csv``. ``safe_pilco`` must be importable on every node.

A backend is given :class:`Task` objects and calls ``started(task)`` when a member is sent off and
``finished(task, result)`` when its result (``{"status", "error", "wall_seconds"}``) is back; a
member whose process dies is reported as failed, never raised.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import progress
from .spec import Member, SweepError
from .status import episodes_done, total_episodes

if TYPE_CHECKING:
    from ..experiment.config import ExperimentConfig

#: The execution engines of :func:`~safe_pilco.sweep.run_sweep` (``--backend``).
BACKENDS = ("local", "ray")

#: Where progress lines go (``print`` by default).
Say = Callable[[str], None]

#: Seconds between a member's progress lines in its log (GP fit, policy search, kernel build).
MEMBER_INTERVAL = 10.0


def tail(text: str, lines: int = 6, chars: int = 1500) -> str:
    """The last ``lines`` lines of ``text``, at most ``chars`` characters (an error's gist).

    Example:
        >>> text = "\\n".join(["first", "second", "third"])
        >>> tail(text, lines=2).splitlines()
        ['second', 'third']
        >>> tail("x" * 10, chars=4)  # the last characters of an overlong line
        'xxxx'
    """
    return "\n".join(text.rstrip().splitlines()[-lines:])[-chars:]


def execute_member(run_dir: str, config: ExperimentConfig, log_path: str) -> dict[str, Any]:
    """Run (or continue) one member; never raises. Used by every backend, in the worker.

    Holds an exclusive ``flock`` on the member's log file while running (a second process for
    the same member waits for the first). The run's episode lines go to the log, and its
    progress (:class:`safe_pilco.progress.LineReporter`, a line every :data:`MEMBER_INTERVAL`
    seconds, indented) too. Returns ``{"status": "done" | "failed", "error": ...,
    "wall_seconds": ...}``.

    Example:
        >>> import os, tempfile
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=1", "iterations=0", "threads=1"])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     run, log = os.path.join(d, "seed0"), os.path.join(d, "logs", "seed0.log")
        ...     first = execute_member(run, config, log)
        ...     again = execute_member(run, config, log)  # finished: nothing to run
        ...     other = execute_member(run, load_experiment("linear-cars", ["horizon=4", "threads=1"]), log)
        ...     lines = open(log).read().splitlines()
        >>> first["status"], again["status"], other["status"]  # a failure is returned, never raised
        ('done', 'done', 'failed')
        >>> other["error"].splitlines()[-1]
        "safe_pilco.sweep.spec.SweepError: ...: its config.toml differs from this sweep member's configuration in horizon (saved 3, member 4)"
        >>> lines[1]
        'episode 0: random rollout, 3 steps in 0.0 s, realised cost 2.93, violations 0'
    """
    import fcntl  # POSIX only, like the rest of the run-directory code

    from ..experiment.loop import run_experiment
    from ..experiment.run_directory import RunDirectory, first_difference

    t0 = time.perf_counter()
    path = Path(run_dir)
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", buffering=1) as log:
        fcntl.flock(log.fileno(), fcntl.LOCK_EX)
        log.write(f"=== start pid {os.getpid()} at {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        try:
            if episodes_done(path) >= total_episodes(config):
                status, error = "done", ""  # finished meanwhile by another process
            else:
                if path.joinpath("config.toml").exists():
                    # A member continues with the threads it started with (the sweep's --threads
                    # may differ between invocations; the loop resumes only an equal config).
                    saved = RunDirectory(path).read_config()
                    config = dataclasses.replace(config, threads=saved.threads)
                    diff = first_difference(saved.to_dict(), config.to_dict())
                    if diff is not None:
                        raise SweepError(
                            f"{path}: its config.toml differs from this sweep member's "
                            f"configuration in {diff[0]} (saved {diff[1]!r}, member {diff[2]!r})"
                        )
                # Episode lines at the start of a line, the progress of the GP fits and policy
                # searches indented under them every ~10 s (the driver shows both).
                with progress.reporting(progress.LineReporter(log, interval=MEMBER_INTERVAL)):
                    run_experiment(config, path, progress=lambda m: log.write(m + "\n"))
                status, error = "done", ""
        except (Exception, SystemExit) as exc:
            status = "failed"
            error = tail(traceback.format_exc())
            log.write(traceback.format_exc())
            if not error:  # pragma: no cover
                error = f"{type(exc).__name__}: {exc}"
        seconds = time.perf_counter() - t0
        log.write(f"=== {status} after {seconds:.1f} s\n")
    return {"status": status, "error": error, "wall_seconds": round(seconds, 3)}


def _watch_parent(parent: int) -> None:
    """Pool-worker initializer: exit when the sweep's driver is gone (no orphaned members)."""

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, daemon=True, name="sweep-parent-watch").start()


@dataclass
class Task:
    """A member to run, as sent to a backend.

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.sweep.spec import Member
        >>> task = Task(Member("seed0", (), 0), "sweep/seed0", load_experiment("linear-cars"), "sweep/logs/seed0.log")
        >>> task.member.overrides(), task.config.name
        (['seed=0'], 'linear-cars')
    """

    member: Member
    run_dir: str
    config: ExperimentConfig
    log_path: str


#: ``started(task)``: a backend has sent the member off.
Started = Callable[[Task], None]
#: ``finished(task, result)``: the member's result is back (or its process died).
Finished = Callable[[Task, dict[str, Any]], None]


def local_backend(
    tasks: list[Task], workers: int, started: Started, finished: Finished, say: Say
) -> None:
    """Run ``tasks`` in a ``spawn`` process pool of ``workers`` processes, one member per
    worker at a time; a broken pool (a worker killed) fails the members in flight and is renewed.

    Example:
        >>> import os, tempfile
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.sweep.spec import Member
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=1", "iterations=0", "threads=1"])
        >>> events = []
        >>> with tempfile.TemporaryDirectory() as d:  # one worker process (spawned: imports torch, ~3 s)
        ...     task = Task(Member("seed0", (), 0), os.path.join(d, "seed0"), config, os.path.join(d, "seed0.log"))
        ...     local_backend([task], 1, lambda t: events.append(("started", t.member.id)),
        ...                   lambda t, result: events.append((t.member.id, result["status"])), print)
        >>> events
        [('started', 'seed0'), ('seed0', 'done')]
    """
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = list(tasks)
    ctx = multiprocessing.get_context("spawn")
    pool: ProcessPoolExecutor | None = None
    running: dict[Future, Task] = {}
    try:
        while queue or running:
            if pool is None:
                pool = ProcessPoolExecutor(
                    max_workers=workers,
                    mp_context=ctx,
                    initializer=_watch_parent,
                    initargs=(os.getpid(),),
                )
            while queue and len(running) < workers:
                task = queue.pop(0)
                started(task)
                fut = pool.submit(execute_member, task.run_dir, task.config, task.log_path)
                running[fut] = task
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                task = running.pop(fut)
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    broken = True
                    result = {
                        "status": "failed",
                        "error": "the worker process died (killed, or out of memory)",
                    }
                except Exception as exc:  # e.g. a result that could not be sent back
                    result = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                finished(task, result)
            if broken:
                # Every future of a broken pool fails: record those still in flight and renew it.
                for task in list(running.values()):
                    finished(
                        task,
                        {"status": "failed", "error": "the worker pool broke while it ran"},
                    )
                running.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = None
    finally:
        if pool is not None:
            pool.shutdown(wait=not running, cancel_futures=True)


def _ray_member(run_dir: str, config: ExperimentConfig, log_path: str) -> dict[str, Any]:
    """The body of a Ray task (a module-level function, so Ray can ship it by reference)."""
    return execute_member(run_dir, config, log_path)


def ray_backend(
    tasks: list[Task],
    workers: int,
    threads: int,
    address: str | None,
    started: Started,
    finished: Finished,
    say: Say,
) -> None:
    """Run ``tasks`` as Ray tasks of ``threads`` CPUs, ``workers`` in flight, on the cluster at
    ``address`` (default: a local Ray started here and shut down at the end).

    Example:
        >>> import os, sys, tempfile, types
        >>> from unittest import mock
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.sweep.spec import Member
        >>> class Ref:  # a stand-in for Ray that runs each task here, when it is sent off
        ...     def __init__(self, value): self.value = value
        >>> fake = types.SimpleNamespace(init=lambda **kw: None, shutdown=lambda: None,
        ...     remote=lambda **kw: lambda fn: types.SimpleNamespace(remote=lambda *a: Ref(fn(*a))),
        ...     wait=lambda refs, num_returns: (refs[:num_returns], refs[num_returns:]),
        ...     get=lambda ref: ref.value)
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=1", "iterations=0", "threads=1"])
        >>> events = []
        >>> with tempfile.TemporaryDirectory() as d, mock.patch.dict(sys.modules, {"ray": fake}):
        ...     tasks = [Task(Member(f"seed{s}", (), s), os.path.join(d, f"seed{s}"), config,
        ...                   os.path.join(d, f"seed{s}.log")) for s in (0, 1)]
        ...     ray_backend(tasks, 1, 1, None, lambda t: events.append(("started", t.member.id)),
        ...                 lambda t, result: events.append((t.member.id, result["status"])), print)
        >>> events  # one in flight at a time (workers = 1)
        [('started', 'seed0'), ('seed0', 'done'), ('started', 'seed1'), ('seed1', 'done')]
        >>> with mock.patch.dict(sys.modules, {"ray": None}):  # ray not importable
        ...     ray_backend([], 1, 1, None, print, print, print)
        Traceback (most recent call last):
        ...
        safe_pilco.sweep.spec.SweepError: backend 'ray': ray is not installed (pip install 'safe_pilco[ray]' or pip install ray)
    """
    try:
        import ray
    except ImportError as exc:
        raise SweepError(
            "backend 'ray': ray is not installed (pip install 'safe_pilco[ray]' or pip install ray)"
        ) from exc
    init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address:
        init["address"] = address
    else:
        init["num_cpus"] = max(os.cpu_count() or 1, threads)
    ray.init(**init)
    try:
        remote = ray.remote(num_cpus=threads, max_retries=0)(_ray_member)
        queue = list(tasks)
        running: dict[Any, Task] = {}
        while queue or running:
            while queue and len(running) < workers:
                task = queue.pop(0)
                started(task)
                running[remote.remote(task.run_dir, task.config, task.log_path)] = task
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                task = running.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the task's process died
                    result = {"status": "failed", "error": tail(f"{type(exc).__name__}: {exc}")}
                finished(task, result)
    finally:
        ray.shutdown()


def cores() -> int:
    """CPU cores this process may use.

    Example:
        >>> import os
        >>> 1 <= cores() <= (os.cpu_count() or 1)
        True
    """
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1
