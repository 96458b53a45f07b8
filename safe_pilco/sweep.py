"""Seed sweeps and experiment grids: many ordinary runs under one folder, run in parallel.

A sweep is an experiment, ``--set`` overrides, a grid (``key -> values``) and a list of seeds.
Its members are the cartesian product ``grid cells × seeds``; each member is an ordinary run
directory (the layout and resume semantics of :mod:`safe_pilco.runs` / :mod:`safe_pilco.loop`)
directly under the sweep folder::

    DIR/sweep.json        the sweep's specification (re-running with another one is an error)
    DIR/sweep.csv         one row per member: parameters, seed, status, error, summary metrics
    DIR/summary.csv       written by ``safe-pilco summarize DIR``: median and IQR per grid cell
    DIR/logs/ID.log       each member's progress lines (appended on every attempt)
    DIR/ID/               the member's run directory (config.toml, metrics.csv, checkpoint/, ...)

Because members are plain run directories, ``safe-pilco figures DIR`` and ``paper_figs/`` read a
sweep folder as a folder of runs.

Execution engines (no scheduler of our own):

* ``local``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes started
  with ``spawn`` (never the driver's process; a worker runs its members one after another, so
  torch is imported once per worker, not once per member); each member runs with ``threads``
  torch threads (default ``max(1, cores // workers)``, replacing the configuration's
  ``threads``, so that ``workers × threads <= cores``). Workers exit when the driver dies.
* ``ray``: one Ray task per member (``num_cpus = threads``), ``workers`` tasks in flight. With
  ``address`` the driver connects to that cluster, without it Ray starts a local one. The task
  writes the member's run directory itself, so **DIR must be on storage shared by every node at
  the same path** (on one machine it trivially is); the task returns the member's summary row and
  the driver alone writes ``sweep.csv``. ``safe_pilco`` must be importable on every node.

Resumption: a member whose checkpoint holds all its episodes is *done* and is never run again; any
other member is (re)started with :func:`safe_pilco.loop.run_experiment`, which continues from its
checkpoint. A member that raises is recorded as *failed* with the tail of its traceback and the
other members go on; failed members are retried when the sweep is run again. A member's log file
is locked (``flock``) while a process runs it, so two processes never write one run directory.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .experiments import ConfigError, apply_overrides, load_experiment, validate
from .runs import atomic_write_text, read_metrics

SPEC_FILE = "sweep.json"
INDEX_FILE = "sweep.csv"
SUMMARY_FILE = "summary.csv"
LOG_DIR = "logs"
LOCK_FILE = ".sweep.lock"
BACKENDS = ("local", "ray")
STATUSES = ("done", "failed", "pending", "running")

#: Summary metrics of one member (columns of ``sweep.csv`` after the parameters).
METRIC_COLUMNS = [
    "episodes",
    "learned_episodes",
    "rejected_iterations",
    "violations",
    "violation_episodes",
    "final_return",
    "final_cost",
    "first_success",
    "successes",
    "wall_seconds",
]
#: Metrics summarised over seeds by :func:`summarize` (median and interquartile range).
SUMMARY_METRICS = ["violations", "final_return", "first_success"]

Say = Callable[[str], None]


class SweepError(ConfigError):
    """A sweep cannot run as asked (bad seeds or grid, another spec in the folder, ...)."""


# --------------------------------------------------------------------------------- parsing
def parse_seeds(text: str) -> list[int]:
    """Seeds from ``"0-9"``, ``"0,3,5"`` or a mix (``"0-4,10"``); ranges are inclusive."""
    seeds: list[int] = []
    for part in (p.strip() for p in str(text).split(",")):
        match = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if not match:
            raise SweepError(
                f"--seeds {text!r}: expected non-negative integers or ranges like 0-9, got {part!r}"
            )
        lo = int(match.group(1))
        hi = int(match.group(2)) if match.group(2) is not None else lo
        if hi < lo:
            raise SweepError(f"--seeds {text!r}: range {part!r} is empty (expected low-high)")
        seeds.extend(range(lo, hi + 1))
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"--seeds {text!r}: a seed is listed twice")
    return seeds


def _split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` at commas outside brackets, braces and quotes (TOML values)."""
    values, depth, quote, current = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    values.append("".join(current).strip())
    return values


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["key=v1,v2", ...]`` -> ``[(key, [v1, v2]), ...]`` (values kept as TOML text)."""
    grid: list[tuple[str, list[str]]] = []
    for item in items:
        if "=" not in item:
            raise SweepError(f"--grid {item!r}: expected key=value1,value2,...")
        key, text = (s.strip() for s in item.split("=", 1))
        values = _split_values(text)
        if not key or any(v == "" for v in values):
            raise SweepError(f"--grid {item!r}: expected a key and non-empty values")
        if key == "seed":
            raise SweepError(f"--grid {item!r}: give seeds with --seeds, not as a grid key")
        if key == "threads":
            raise SweepError(f"--grid {item!r}: threads are set per worker, not a grid key")
        if key in (k for k, _ in grid):
            raise SweepError(f"--grid {item!r}: key {key!r} is given twice")
        if len(set(values)) != len(values):
            raise SweepError(f"--grid {item!r}: a value is listed twice")
        grid.append((key, values))
    return grid


def _override_key(item: str) -> str:
    return item.split("=", 1)[0].strip()


# --------------------------------------------------------------------------------- members
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def safe_name(text: str, *, limit: int = 60) -> str:
    """A file-name component made of ``[A-Za-z0-9._+-]`` only, never starting with ``.`` or ``-``.

    Anything else becomes ``_``; when that (or truncation to ``limit`` characters) changed the
    text, 8 hex digits of the SHA-256 of the original are appended so that different values never
    share a name. ``"../x"`` becomes ``"_x-<hash>"``: a name cannot leave its folder.
    """
    clean = _UNSAFE.sub("_", text)
    clean = re.sub(r"^[.-]", "_", clean)
    clean = clean[:limit] or "_"
    if clean != text:
        clean = f"{clean}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"
    return clean


@dataclass(frozen=True)
class Member:
    """One run of a sweep: a grid cell ``params ((key, value text), ...)`` and a ``seed``."""

    id: str
    params: tuple[tuple[str, str], ...]
    seed: int

    def overrides(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.params] + [f"seed={self.seed}"]


def expand(grid: Sequence[tuple[str, Sequence[str]]], seeds: Sequence[int]) -> list[Member]:
    """The members ``cells × seeds`` in grid order (the last grid key varies fastest, then seed).

    Ids are ``key-value_..._seedS`` built from :func:`safe_name`, unique by construction.
    """
    keys = [k for k, _ in grid]
    members = []
    for values in itertools.product(*(v for _, v in grid)):
        params = tuple(zip(keys, values, strict=True))
        stem = "_".join(safe_name(f"{k}-{v}") for k, v in params)
        for seed in seeds:
            mid = f"{stem}_seed{seed}" if stem else f"seed{seed}"
            members.append(Member(mid, params, int(seed)))
    ids = [m.id for m in members]
    if len(set(ids)) != len(ids):  # pragma: no cover - the hashes make this practically impossible
        raise SweepError(f"grid: two members would share a directory name ({ids})")
    return members


def member_dir(root: Path, member: Member) -> Path:
    """``root / member.id``, checked to lie directly inside ``root``."""
    path = root / member.id
    if path.resolve().parent != root.resolve():
        raise SweepError(f"member {member.id!r}: its directory would leave {root}")
    return path


# ------------------------------------------------------------------------------------ spec
@dataclass
class SweepSpec:
    """What a sweep runs; stored as ``DIR/sweep.json`` and compared on every re-run."""

    experiment: str
    overrides: list[str]
    grid: list[tuple[str, list[str]]]
    seeds: list[int]
    base_config: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "experiment": self.experiment,
            "overrides": list(self.overrides),
            "grid": [[k, list(v)] for k, v in self.grid],
            "seeds": list(self.seeds),
            "base_config": self.base_config,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SweepSpec:
        return cls(
            data["experiment"],
            list(data["overrides"]),
            [(k, list(v)) for k, v in data["grid"]],
            [int(s) for s in data["seeds"]],
            data.get("base_config", {}),
        )

    def members(self) -> list[Member]:
        return expand(self.grid, self.seeds)


def _without_threads(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in ("threads", "seed")}


def make_spec(
    experiment: str,
    seeds: Sequence[int],
    grid: Sequence[tuple[str, Sequence[str]]] = (),
    overrides: Sequence[str] = (),
) -> SweepSpec:
    """Validate the base configuration (experiment + overrides) and build the spec.

    ``threads`` overrides are dropped: a sweep sets threads per worker.
    """
    if not seeds:
        raise SweepError("--seeds: expected at least one seed")
    kept = [o for o in overrides if _override_key(o) != "threads"]
    grid_keys = {k for k, _ in grid}
    for item in kept:
        if _override_key(item) == "seed":
            raise SweepError(f"--set {item!r}: give seeds with --seeds")
        if _override_key(item) in grid_keys:
            raise SweepError(f"--set {item!r}: the key is also a --grid key")
    base = load_experiment(experiment, kept)
    return SweepSpec(
        experiment, kept, [(k, list(v)) for k, v in grid], list(seeds), _without_threads(base)
    )


def _spec_differences(old: SweepSpec, new: SweepSpec) -> list[str]:
    a, b = old.to_json(), new.to_json()
    return [k for k in a if a[k] != b[k]]


def member_config(spec: SweepSpec, member: Member, threads: int) -> dict[str, Any]:
    """The member's validated configuration (raises :class:`ConfigError` naming the key)."""
    config = load_experiment(spec.experiment, [*spec.overrides, *member.overrides()])
    config = apply_overrides(config, [f"threads={threads}"])
    validate(config)
    return config


# -------------------------------------------------------------------------- member status
def episodes_done(run_dir: Path) -> int:
    """Episodes (iterations) in the run's checkpoint; 0 without one."""
    state = run_dir / "checkpoint" / "state.json"
    try:
        return int(json.loads(state.read_text())["iterations_done"])
    except (FileNotFoundError, KeyError, ValueError, TypeError):
        return 0


def total_episodes(config: dict[str, Any]) -> int:
    return int(config["random_rollouts"]) + int(config["iterations"])


def _float(text: Any) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _int(text: Any) -> int:
    value = _float(text)
    return int(value) if math.isfinite(value) else 0


def run_metrics(run_dir: Path) -> dict[str, Any]:
    """Summary metrics of one run directory from its ``metrics.csv``.

    ``violations``: violating steps summed over the learned episodes; ``violation_episodes``:
    learned episodes with at least one; ``final_return`` / ``final_cost``: realised return /
    cost of the last learned episode; ``first_success``: the learning iteration (1 = the first
    after the random rollouts, rejected iterations counted) of the first successful learned
    episode, ``inf`` if none succeeded; ``successes``: successful learned episodes.
    """
    try:
        rows = read_metrics(run_dir)
    except FileNotFoundError:
        return {}
    learned = [r for r in rows if r["kind"] == "learned"]
    n_random = sum(r["kind"] == "random" for r in rows)
    successes = [int(r["episode"]) for r in learned if _float(r["success"]) == 1]
    out: dict[str, Any] = {
        "episodes": len(rows),
        "learned_episodes": len(learned),
        "rejected_iterations": sum(r["kind"] == "rejected" for r in rows),
        "violations": int(sum(_float(r["violations"]) for r in learned)),
        "violation_episodes": sum(_float(r["violations"]) > 0 for r in learned),
        "successes": len(successes),
        "first_success": (successes[0] - n_random + 1) if successes else math.inf,
    }
    if learned:
        out["final_return"] = _float(learned[-1]["realised_return"])
        out["final_cost"] = _float(learned[-1]["realised_cost"])
    return out


# -------------------------------------------------------------------------------- workers
def _tail(text: str, lines: int = 6, chars: int = 1500) -> str:
    return "\n".join(text.rstrip().splitlines()[-lines:])[-chars:]


def execute_member(run_dir: str, config: dict[str, Any], log_path: str) -> dict[str, Any]:
    """Run (or continue) one member; never raises. Used by every backend, in the worker.

    Holds an exclusive ``flock`` on the member's log file while running (a second process for
    the same member waits for the first). Returns ``{"status": "done" | "failed", "error": ...,
    "wall_seconds": ...}``.
    """
    import fcntl  # POSIX only, like the rest of the run-directory code

    from .loop import read_run_config, run_experiment
    from .runs import first_difference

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
                    saved = read_run_config(path)
                    config = dict(config, threads=saved["threads"])
                    diff = first_difference(saved, config)
                    if diff is not None:
                        raise SweepError(
                            f"{path}: its config.toml differs from this sweep member's "
                            f"configuration in {diff[0]} (saved {diff[1]!r}, member {diff[2]!r})"
                        )
                run_experiment(config, path, progress=lambda m: log.write(m + "\n"))
                status, error = "done", ""
        except (Exception, SystemExit) as exc:
            status = "failed"
            error = _tail(traceback.format_exc())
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
    """A member to run, as sent to a backend."""

    member: Member
    run_dir: str
    config: dict[str, Any]
    log_path: str


Started = Callable[[Task], None]
Finished = Callable[[Task, dict[str, Any]], None]


def _local_backend(
    tasks: list[Task], workers: int, started: Started, finished: Finished, say: Say
) -> None:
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


def _ray_member(run_dir: str, config: dict[str, Any], log_path: str) -> dict[str, Any]:
    """The body of a Ray task (a module-level function, so Ray can ship it by reference)."""
    return execute_member(run_dir, config, log_path)


def _ray_backend(
    tasks: list[Task],
    workers: int,
    threads: int,
    address: str | None,
    started: Started,
    finished: Finished,
    say: Say,
) -> None:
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
                    result = {"status": "failed", "error": _tail(f"{type(exc).__name__}: {exc}")}
                finished(task, result)
    finally:
        ray.shutdown()


# --------------------------------------------------------------------------------- driver
INDEX_TAIL = ["status", "attempts", "error", *METRIC_COLUMNS]


def index_csv(rows: list[dict[str, Any]], grid_keys: Sequence[str]) -> str:
    buffer = io.StringIO()
    fields = ["member", *grid_keys, "seed", *INDEX_TAIL]
    writer = csv.DictWriter(buffer, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buffer.getvalue()


def read_index(root: Path | str) -> list[dict[str, str]]:
    """The rows of ``DIR/sweep.csv`` (strings); empty if there is none."""
    path = Path(root) / INDEX_FILE
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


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
        diff = _spec_differences(old, spec)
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


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@dataclass
class SweepResult:
    """The outcome of :func:`run_sweep`: one row per member (the rows of ``sweep.csv``)."""

    root: Path
    rows: list[dict[str, Any]]
    ran: list[str]

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)

    @property
    def ok(self) -> bool:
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
            "attempts": _int(old.get("attempts")),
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
                _local_backend(tasks, workers, started, finished, say)
            else:
                _ray_backend(tasks, workers, threads, address, started, finished, say)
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


# ------------------------------------------------------------------------------ summaries
def quantile(values: Sequence[float], q: float) -> float:
    """The ``q``-quantile with linear interpolation between order statistics (numpy's default,
    Hyndman-Fan type 7), where ``+inf`` values (never succeeded) are ordinary, largest values.

    ``x_(h)`` for ``h = (n - 1) q``: ``x_lo + (h - lo)(x_hi - x_lo)``, and ``x_lo`` when both
    neighbours are equal (so ``inf`` stays ``inf`` instead of ``inf - inf = nan``). ``nan`` when
    ``values`` is empty.
    """
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q: expected 0 <= q <= 1, got {q}")
    xs = sorted(float(v) for v in values if not math.isnan(float(v)))
    if not xs:
        return math.nan
    h = (len(xs) - 1) * q
    lo, hi = math.floor(h), math.ceil(h)
    a, b = xs[lo], xs[hi]
    if a == b or h == lo:
        return a
    if math.isinf(b):
        return math.inf
    return a + (h - lo) * (b - a)


def _cell_rows(rows: list[dict[str, Any]], grid_keys: Sequence[str]) -> dict[tuple, list[dict]]:
    cells: dict[tuple, list[dict]] = {}
    for row in rows:
        cells.setdefault(tuple(row.get(k, "") for k in grid_keys), []).append(row)
    return cells


def summarize(root: Path | str) -> list[dict[str, Any]]:
    """Median and interquartile range over seeds of each grid cell (writes ``DIR/summary.csv``).

    Members that are done are summarised from their own ``metrics.csv``; the status of the others
    comes from ``sweep.csv``. Columns: the grid keys, ``members``, ``done``, ``failed``, for each
    of ``violations``, ``final_return`` and ``first_success`` the ``_median``, ``_q25`` and
    ``_q75`` over the done seeds (``first_success = inf`` for a seed that never succeeded), and
    ``success_seeds`` (done seeds with at least one successful learned episode).
    """
    from .loop import read_run_config

    root = Path(root)
    path = root / SPEC_FILE
    if not path.exists():
        raise SweepError(f"{root}: not a sweep folder (no {SPEC_FILE})")
    spec = SweepSpec.from_json(json.loads(path.read_text()))
    grid_keys = [k for k, _ in spec.grid]
    index = {r["member"]: r for r in read_index(root)}
    rows = []
    for member in spec.members():
        row: dict[str, Any] = {**dict(member.params), "seed": member.seed}
        run = member_dir(root, member)
        metrics = run_metrics(run)
        # done: all episodes in the checkpoint (the loop's own record), whatever the index says
        try:
            config_total: int | None = total_episodes(read_run_config(run))
        except ConfigError:
            config_total = None
        if config_total is not None and episodes_done(run) >= config_total:
            row.update(status="done", **metrics)
        else:
            row.update(status=index.get(member.id, {}).get("status", "pending"))
        rows.append(row)
    out = []
    for cell, members in _cell_rows(rows, grid_keys).items():
        done = [m for m in members if m["status"] == "done"]
        entry: dict[str, Any] = dict(zip(grid_keys, cell, strict=True))
        entry.update(
            members=len(members),
            done=len(done),
            failed=sum(m["status"] == "failed" for m in members),
        )
        for metric in SUMMARY_METRICS:
            values = [_float(m.get(metric)) for m in done]
            for name, q in (("median", 0.5), ("q25", 0.25), ("q75", 0.75)):
                entry[f"{metric}_{name}"] = quantile(values, q)
        entry["success_seeds"] = sum(_float(m.get("successes")) > 0 for m in done)
        out.append(entry)
    fields = [*grid_keys, "members", "done", "failed"]
    fields += [f"{m}_{s}" for m in SUMMARY_METRICS for s in ("median", "q25", "q75")]
    fields.append("success_seeds")
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for entry in out:
        writer.writerow({k: _fmt(v) for k, v in entry.items()})
    atomic_write_text(root / SUMMARY_FILE, buffer.getvalue())
    return out


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return ""
        return "inf" if math.isinf(value) else f"{value:.6g}"
    return str(value)


def format_summary(entries: list[dict[str, Any]], grid_keys: Sequence[str]) -> str:
    """A plain-text table of :func:`summarize`'s entries: ``median [q25, q75]`` per metric."""
    head = [*grid_keys, "done/members", "violations", "final return", "first success", "succ."]
    lines = [head]
    for e in entries:
        cells = []
        for metric in ("violations", "final_return", "first_success"):
            m, lo, hi = (e[f"{metric}_{s}"] for s in ("median", "q25", "q75"))
            cells.append("-" if math.isnan(m) else f"{_fmt(m)} [{_fmt(lo)}, {_fmt(hi)}]")
        lines.append(
            [
                *(str(e[k]) for k in grid_keys),
                f"{e['done']}/{e['members']}",
                *cells,
                f"{e['success_seeds']}/{e['done']}",
            ]
        )
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in lines
    )


# ---------------------------------------------------------------------------- command line
def add_sweep_commands(subparsers: Any) -> None:
    """The ``sweep`` and ``summarize`` sub-commands of ``safe-pilco``."""
    p = subparsers.add_parser(
        "sweep",
        help="run an experiment over seeds and a grid of settings (resumable)",
        description="Run EXPERIMENT for every grid cell × seed as run directories under --out; "
        "re-running the same command skips finished members and resumes interrupted ones.",
    )
    p.add_argument("experiment", help="a built-in name or a TOML file")
    p.add_argument("--seeds", default="0", help="seeds, e.g. 0-9 or 0,2,5 (default 0)")
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="a grid axis (repeatable; the cartesian product is run), e.g. safety.threshold=0.01,0.05",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration key for every member",
    )
    p.add_argument("--workers", type=int, default=1, help="members run at once (default 1)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads per member (default: cores // workers)",
    )
    p.add_argument("--backend", choices=BACKENDS, default="local", help="default: local")
    p.add_argument(
        "--address", help="Ray cluster address (ray backend; default: start a local one)"
    )
    p.add_argument("--out", required=True, help="the sweep folder")
    p.set_defaults(func=_sweep_command)
    s = subparsers.add_parser(
        "summarize", help="median and IQR over seeds per grid cell of a sweep (DIR/summary.csv)"
    )
    s.add_argument("sweep_dir")
    s.set_defaults(func=_summarize_command)


def _sweep_command(args: Any) -> int:
    try:
        result = run_sweep(
            args.experiment,
            args.out,
            seeds=parse_seeds(args.seeds),
            grid=parse_grid(args.grid),
            overrides=args.set,
            workers=args.workers,
            threads=args.threads,
            backend=args.backend,
            address=args.address,
        )
    except KeyboardInterrupt:
        print(f"interrupted: run the same command again to resume the sweep in {args.out}")
        return 130
    for row in result.rows:
        if row["status"] == "failed":
            print(f"failed: {row['member']}: {row['error'].splitlines()[-1]}")
    return 0 if result.ok else 1


def _summarize_command(args: Any) -> int:
    entries = summarize(args.sweep_dir)
    spec = SweepSpec.from_json(json.loads((Path(args.sweep_dir) / SPEC_FILE).read_text()))
    print(format_summary(entries, [k for k, _ in spec.grid]))
    print(f"saved {Path(args.sweep_dir) / SUMMARY_FILE}")
    return 0


__all__ = [
    "Member",
    "SweepError",
    "SweepResult",
    "SweepSpec",
    "add_sweep_commands",
    "execute_member",
    "expand",
    "parse_grid",
    "parse_seeds",
    "quantile",
    "run_metrics",
    "run_sweep",
    "safe_name",
    "summarize",
]
