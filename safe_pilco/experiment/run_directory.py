"""Run directories: layout, atomic writes and checkpoints (no pickle anywhere).

Layout of a run directory::

    owner.lock           the lock of the process that runs the loop in it (see :class:`RunLock`)
    config.toml          the full configuration (written once, at the start)
    metrics.csv          one row per finished episode
    data.npz             every transition of the finished episodes
    episodes/NNN.npz     each episode's trajectory and, for learned episodes, its predictions
    checkpoint/          state.json (progress, metrics rows, checksums of the files beside it),
                         model.npz, controller.npz, last_accepted.npz
    checkpoint.prev/     the previous checkpoint generation (same files)

Every file is written to a temporary name and moved into place with ``os.replace`` (atomic on
POSIX). A checkpoint generation is written whole into ``checkpoint.new/`` (``state.json`` last,
listing the SHA-256 of the other files and of its own content) and then rotated in: ``checkpoint.prev/`` is removed,
``checkpoint/`` is renamed to ``checkpoint.prev/`` and ``checkpoint.new/`` to ``checkpoint/``
(each a single atomic rename). A crash at any point leaves at least one complete generation.
:meth:`RunDirectory.read_checkpoint` verifies ``checkpoint/`` against its checksums, hands it to
the caller's ``use`` function (which checks the episode files it names and rebuilds the model)
and, when the generation is missing, truncated, corrupted, refused or cannot be used, warns
(naming the file) and falls back to ``checkpoint.prev/``; at most one episode is then
recomputed, identically (the loop's randomness is a function of the seed and the episode
index). Only the current checkpoint format, checksummed throughout, is read: a ``state.json``
without its ``format`` and ``state_sha256`` is refused, never taken for an older layout. Everything is plain arrays (``.npz`` loaded
with ``allow_pickle=False``), JSON or TOML: loading a run never executes code from it.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import io
import json
import os
import shutil
import tempfile
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np

from ..errors import RunDirectoryError
from .config import ExperimentConfig, complete_config, read_toml

T = TypeVar("T")

METRIC_FIELDS = [
    "episode",
    "kind",
    "steps",
    "realised_cost",
    "realised_return",
    "predicted_cost",
    "predicted_cost_std_bound",
    "violations",
    "success",
    "model_seconds",
    "policy_seconds",
    "rollout_seconds",
    "log_evidence",
    "num_data",
    "predicted_risk",
    "rejected_candidates",
    "penalty",
    "decision",
    "model_type",
    "interventions",
    "sampled_risk",
    "sampled_risk_bound",
    "verify_samples",
    "verify_confidence",
    "monitor_exits",
    "handovers",
    "handover_step",
]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + ``os.replace``).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = Path(d) / "a.bin"
        ...     atomic_write_bytes(path, b"abc")
        ...     path.read_bytes(), sorted(p.name for p in Path(d).iterdir())  # no temporary file left
        (b'abc', ['a.bin'])
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_write_bytes`).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     atomic_write_text(Path(d) / "a.txt", "héllo")
        ...     (Path(d) / "a.txt").read_text(encoding="utf-8")
        'héllo'
    """
    atomic_write_bytes(path, text.encode())


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The bytes of an ``.npz`` archive (uncompressed) holding ``arrays``.

    Example:
        >>> data = npz_bytes({"x": np.arange(3.0)})
        >>> data[:2], sorted(np.load(io.BytesIO(data)).files)  # a zip archive
        (b'PK', ['x'])
    """
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
    return buffer.getvalue()


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write arrays as ``.npz`` atomically; returns the SHA-256 of the written bytes.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     digest = atomic_write_npz(Path(d) / "a.npz", {"x": np.eye(2)})
        ...     digest == sha256(Path(d) / "a.npz"), load_npz(Path(d) / "a.npz")["x"].tolist()
        (True, [[1.0, 0.0], [0.0, 1.0]])
    """
    data = npz_bytes(arrays)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """Load a ``.npz`` of plain arrays.

    Pickled objects (object arrays) are refused, never unpickled. Raises :class:`ValueError`
    naming ``path`` when the file holds pickled objects or is not a readable ``.npz``.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = Path(d) / "bad.npz"
        ...     np.savez(path, x=np.array([None], dtype=object))
        ...     try:
        ...         load_npz(path)
        ...     except ValueError as error:
        ...         print("refused:" in str(error), "pickled" in str(error))
        True True
    """
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("expected an .npz archive of arrays, got a single array")
        with data:
            return {k: data[k] for k in data.files}
    except ValueError as exc:
        if "pickled" in str(exc):
            raise ValueError(
                f"{path}: refused: not an .npz archive of arrays (a pickle or an unknown format; "
                "run files are never unpickled)"
            ) from exc
        if "Object arrays" in str(exc):
            raise ValueError(
                f"{path}: refused: it holds pickled Python objects (object arrays); run files "
                "contain plain numeric arrays only and are never unpickled"
            ) from exc
        raise ValueError(f"{path}: not a valid .npz file of arrays ({exc})") from exc
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc})") from exc


def sha256(path: Path) -> str:
    """The SHA-256 (hex) of the file at ``path``.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     atomic_write_bytes(Path(d) / "e", b"")
        ...     sha256(Path(d) / "e")[:16]  # of the empty string
        'e3b0c44298fc1c14'
    """
    return hashlib.sha256(path.read_bytes()).hexdigest()


def metrics_csv(rows: list[dict[str, Any]]) -> str:
    """The text of ``metrics.csv``: the :data:`METRIC_FIELDS` columns, one row per dict (other keys left out, missing ones empty).

    Example:
        >>> text = metrics_csv([{"episode": 0, "kind": "random", "other": 1}])
        >>> text.splitlines()[0].split(",")[:3], text.splitlines()[1][:10]
        (['episode', 'kind', 'steps'], '0,random,,')
    """
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=METRIC_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buffer.getvalue()


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    """The rows of ``metrics.csv`` as dicts of strings.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     atomic_write_text(Path(d) / "metrics.csv", metrics_csv([{"episode": 3, "kind": "learned"}]))
        ...     row, = read_metrics(Path(d))
        ...     row["episode"], row["kind"], row["steps"]
        ('3', 'learned', '')
    """
    with open(run_dir / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


#: An episode index (``int``) or an array of them.
EpisodeIndex = TypeVar("EpisodeIndex", int, np.ndarray)


def learned_episode(index: EpisodeIndex, random_rollouts: int) -> EpisodeIndex:
    """The learned-episode number of the ``metrics.csv`` episode ``index``: ``k = i − R + 1``.

    ``metrics.csv`` and ``episodes/NNN.npz`` count every episode from 0, the ``R =
    random_rollouts`` random rollouts included; people (the CLI, the sweep summaries, the figures
    and the README) count *learned episodes*: ``k = 1`` is the first episode after the random
    rollouts, and an iteration whose candidates were all rejected (nothing run) still counts.
    The random rollouts get ``k = 1 − R, ..., 0``. Works elementwise on an integer array.

    Example:
        >>> learned_episode(5, random_rollouts=5)
        1
        >>> learned_episode(np.arange(4), random_rollouts=2).tolist()
        [-1, 0, 1, 2]
    """
    if isinstance(random_rollouts, bool) or not isinstance(random_rollouts, int | np.integer):
        raise TypeError(f"random_rollouts: expected an integer, got {random_rollouts!r}")
    if random_rollouts < 0:
        raise ValueError(f"random_rollouts: expected an integer >= 0, got {random_rollouts}")
    return index - int(random_rollouts) + 1


class RunDirectory:
    """Paths and checkpoint I/O of one run directory.

    Example:
        >>> import tempfile
        >>> run = RunDirectory("runs/lc")
        >>> run.config_path, run.episode_path(7), run.checkpoint_dir
        (PosixPath('runs/lc/config.toml'), PosixPath('runs/lc/episodes/007.npz'), PosixPath('runs/lc/checkpoint'))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     RunDirectory(d).read_checkpoint() is None  # no checkpoint yet
        True
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    @property
    def config_path(self) -> Path:
        """The run's saved configuration, ``ROOT/config.toml``."""
        return self.root / "config.toml"

    @property
    def checkpoint_dir(self) -> Path:
        """The current checkpoint generation."""
        return self.root / "checkpoint"

    @property
    def previous_checkpoint_dir(self) -> Path:
        """The previous checkpoint generation (the fallback)."""
        return self.root / "checkpoint.prev"

    @property
    def _new_checkpoint_dir(self) -> Path:
        return self.root / "checkpoint.new"

    def episode_path(self, index: int) -> Path:
        """The arrays of episode ``index`` (from 0), ``ROOT/episodes/NNN.npz``."""
        return self.root / "episodes" / f"{index:03d}.npz"

    def read_config(self) -> ExperimentConfig:
        """The configuration saved in ``config.toml``, completed with the defaults and validated
        (:func:`~safe_pilco.experiment.config.complete_config`: a ``policy.batched = false`` of
        earlier versions is dropped); :class:`~safe_pilco.errors.RunDirectoryError` when there is
        none, :class:`~safe_pilco.experiment.config.ConfigError` when it is invalid."""
        if not self.config_path.exists():
            if self.root.is_dir():  # an owner that has just started has not written it yet
                RunLock(self.root).check_free()
            raise RunDirectoryError(f"{self.root}: not a run directory (no config.toml)")
        return complete_config(read_toml(self.config_path))

    def prepare(self) -> None:
        """Create the folder if needed; :class:`~safe_pilco.errors.RunDirectoryError` when it
        is a file, cannot be created or written, or is a non-empty folder that holds no run."""
        root = self.root
        if root.exists() and not root.is_dir():
            raise RunDirectoryError(f"{root}: exists and is not a directory")
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunDirectoryError(
                f"{root}: cannot create the run directory ({exc.strerror})"
            ) from exc
        if not os.access(root, os.W_OK | os.X_OK):
            raise RunDirectoryError(f"{root}: the run directory is not writable")
        RunLock(root).check_free()  # an owner may be writing its first files right now
        foreign = sorted(p.name for p in root.iterdir() if p.name != RunLock.FILENAME)
        if foreign and not self.config_path.exists():
            more = " and more" if len(foreign) > 1 else ""
            raise RunDirectoryError(
                f"{root}: not empty and not a run directory (no config.toml; holds "
                f"{foreign[0]!r}{more}); choose another --out"
            )

    def check_config(self, config: ExperimentConfig) -> None:
        """:class:`~safe_pilco.errors.RunDirectoryError` naming the first differing key (with
        both values) unless ``config`` equals the saved configuration, every key alike."""
        saved = self.read_config()
        diff = first_difference(saved.to_dict(), config.to_dict())
        if diff is not None:
            key, was, given = diff
            raise RunDirectoryError(
                f"{self.root}: holds a run of {saved.name!r} seed {saved.seed} "
                f"whose {key} is {was!r}, not {given!r}; continue it with "
                f"`safe-pilco resume {self.root}` or choose another --out"
            )

    def write_checkpoint(
        self, state: dict[str, Any], arrays: dict[str, dict[str, np.ndarray]]
    ) -> None:
        """Write a new checkpoint generation: ``arrays[name]`` as ``name.npz``, then
        ``state.json`` with their checksums, in ``checkpoint.new/``; then rotate it in
        (``checkpoint/`` becomes ``checkpoint.prev/``). See the module doc for the crash safety.
        """
        new, current, prev = (
            self._new_checkpoint_dir,
            self.checkpoint_dir,
            self.previous_checkpoint_dir,
        )
        if new.exists():  # left by an interrupted write: never read, replaced now
            shutil.rmtree(new)
        checksums = {}
        for name, content in arrays.items():
            checksums[f"{name}.npz"] = atomic_write_npz(new / f"{name}.npz", content)
        state = dict(state, checksums=checksums, format=CHECKPOINT_FORMAT)
        state["state_sha256"] = _state_digest(state)
        atomic_write_text(new / "state.json", json.dumps(state, indent=1))
        _fsync_dir(new)
        if current.exists():
            if prev.exists():
                shutil.rmtree(prev)
            os.replace(current, prev)
        os.replace(new, current)
        _fsync_dir(self.root)

    def read_checkpoint(
        self,
        use: Callable[[dict[str, Any], dict[str, dict[str, np.ndarray]]], T] | None = None,
    ) -> T | tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]] | None:
        """The newest checkpoint generation that verifies and can be used, or ``None`` if there
        is none.

        ``checkpoint/`` is tried first, then ``checkpoint.prev/``. Each generation that verifies
        against its checksums is passed to ``use(state, arrays)`` (default: returned as it is);
        a :class:`ValueError` from ``use`` (an episode file it needs is damaged, a saved
        parameter cannot be loaded) counts as a failed generation. Falling back emits a
        :class:`CheckpointWarning` naming the file that failed. Raises
        :class:`~safe_pilco.errors.RunDirectoryError` (naming each file and its problem) when
        generations exist but none can be used.
        """
        problems: list[str] = []
        for folder in (self.checkpoint_dir, self.previous_checkpoint_dir):
            if not folder.exists():
                if folder == self.checkpoint_dir and self.previous_checkpoint_dir.exists():
                    problems.append(f"{folder}: missing")
                continue
            try:
                state, arrays = _read_generation(folder)
                result = (state, arrays) if use is None else use(state, arrays)
            except ValueError as exc:
                problems.append(str(exc))
                continue
            if problems:
                warnings.warn(
                    f"{problems[-1]}; resuming from the previous checkpoint {folder}",
                    CheckpointWarning,
                    stacklevel=2,
                )
            return result
        if problems:
            raise RunDirectoryError("no usable checkpoint: " + "; ".join(problems))
        return None


#: Version of the checkpoint layout written in ``state.json`` ("format"). 2 added the
#: ``state_sha256`` checksum of ``state.json`` itself; 3 stores the model's unconstrained
#: parameters exactly as fitted (format 2 stored transformed values that do not round-trip).
#: Formats 2 and 3 are read; format 1 (no checksum of ``state.json``) is refused.
CHECKPOINT_FORMAT = 3
READABLE_FORMATS = (2, 3)


class CheckpointWarning(RuntimeWarning):
    """A checkpoint generation failed verification and an older one is used instead.

    Example:
        >>> issubclass(CheckpointWarning, RuntimeWarning)
        True
    """


def _fsync_dir(path: Path) -> None:
    """Flush a folder's entries (renames) to disk where the platform allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _state_digest(state: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of ``state`` (without its own ``state_sha256``)."""
    canonical = json.dumps(
        {k: v for k, v in state.items() if k != "state_sha256"},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def _read_generation(folder: Path) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    """Read and verify one checkpoint generation; :class:`ValueError` names the bad file."""
    state_path = folder / "state.json"
    if not state_path.exists():
        raise ValueError(f"{state_path}: missing (incomplete checkpoint)")
    try:
        state = json.loads(state_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{state_path}: corrupted checkpoint state ({exc})") from exc
    if not isinstance(state, dict):
        raise ValueError(f"{state_path}: corrupted checkpoint state (not a JSON object)")
    # Every readable format checksums state.json itself: a state without the checksum, or
    # claiming a format without one, is refused (removing the keys must not skip the check).
    if state.get("format") not in READABLE_FORMATS or "state_sha256" not in state:
        raise ValueError(
            f"{state_path}: refused: format {state.get('format')!r} without a checksum of "
            f"state.json (readable formats: {', '.join(map(str, READABLE_FORMATS))}, each "
            "checksummed)"
        )
    if state.pop("state_sha256") != _state_digest(state):
        raise ValueError(f"{state_path}: does not match its own checksum (corrupted)")
    checksums = state.get("checksums")
    if not isinstance(checksums, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in checksums.items()
    ):
        raise ValueError(f"{state_path}: corrupted checkpoint state (no table of checksums)")
    arrays = {}
    for filename, digest in checksums.items():
        path = folder / filename
        if Path(filename).name != filename or not filename.endswith(".npz"):
            raise ValueError(f"{state_path}: refused file name {filename!r} in its checksums")
        if not path.exists() or sha256(path) != digest:
            raise ValueError(f"{path}: missing or does not match its checksum in state.json")
        arrays[filename.removesuffix(".npz")] = load_npz(path)
    return state, arrays


def first_difference(saved: Any, given: Any, prefix: str = "") -> tuple[str, Any, Any] | None:
    """The first key path (in ``saved``'s order) at which two configurations differ, with the
    saved and the given value; ``None`` when they are equal. Integers and floats of equal value
    are equal (TOML writes ``1.0`` where a user may give ``1``).

    Example:
        >>> first_difference({"horizon": 30, "cost": {"width": 1}}, {"horizon": 30.0, "cost": {"width": 2}})
        ('cost.width', 1, 2)
        >>> first_difference({"a": [1, 2]}, {"a": [1, 2]}) is None
        True
    """
    if isinstance(saved, dict) and isinstance(given, dict):
        for key in [*saved, *(k for k in given if k not in saved)]:
            path = f"{prefix}.{key}" if prefix else str(key)
            if key not in saved or key not in given:
                return path, saved.get(key, "<absent>"), given.get(key, "<absent>")
            found = first_difference(saved[key], given[key], path)
            if found is not None:
                return found
        return None
    if isinstance(saved, list) and isinstance(given, list) and len(saved) == len(given):
        for i, (a, b) in enumerate(zip(saved, given, strict=True)):
            found = first_difference(a, b, f"{prefix}[{i}]")
            if found is not None:
                return found
        return None
    if isinstance(saved, bool) or isinstance(given, bool):
        same = type(saved) is type(given) and saved == given
    else:
        same = saved == given
    return None if same else (prefix, saved, given)


class RunLock:
    """Exclusive ownership of a run directory for one process: an ``flock`` on ``owner.lock``.

    The operating system releases the lock when the process ends, however it ends (``kill -9``
    included), so there is no stale lock to detect and no age to guess. The file holds the
    owner's pid, for the message another process gets. :meth:`acquire` never waits: a second
    process gets :class:`~safe_pilco.errors.RunDirectoryError` naming the directory and the
    owner's pid, having changed nothing in the directory.

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d, RunLock(d):
        ...     pass
    """

    FILENAME = "owner.lock"

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        """The lock file, ``ROOT/owner.lock``."""
        return self.root / self.FILENAME

    def owner(self) -> str:
        """The pid recorded by the current (or last) owner, or ``"unknown"``."""
        try:
            return self.path.read_text().strip() or "unknown"
        except OSError:
            return "unknown"

    def check_free(self) -> None:
        """:class:`~safe_pilco.errors.RunDirectoryError` (as :meth:`acquire`'s) when another
        process holds the lock now; creates nothing and takes nothing (a free lock is released
        at once)."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise self._busy() from None
            raise
        finally:
            os.close(fd)

    def _busy(self) -> RunDirectoryError:
        return RunDirectoryError(
            f"{self.root}: in use by another safe-pilco process (pid {self.owner()}); "
            "wait for it to finish or stop it first"
        )

    def acquire(self) -> RunLock:
        """Take the lock (never waits) and record this process's pid; :class:`~safe_pilco.errors.RunDirectoryError` when another process holds it."""
        if self._fd is not None:
            raise RuntimeError(f"{self.root}: this RunLock is held already")
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise self._busy() from None
            raise
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        """Give the lock back (nothing happens when it is not held)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)  # closing the descriptor releases the flock

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()
