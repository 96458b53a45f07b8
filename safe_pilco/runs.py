"""Run directories: layout, atomic writes and checkpoints (no pickle anywhere).

Layout of a run directory::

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
:meth:`RunDirectory.read_checkpoint` verifies ``checkpoint/`` against its checksums and, when it
is missing, truncated, corrupted or refused, warns (naming the file) and falls back to
``checkpoint.prev/``; at most one episode is then recomputed, identically (the loop's randomness
is a function of the seed and the episode index). Everything is plain arrays (``.npz`` loaded
with ``allow_pickle=False``), JSON or TOML: loading a run never executes code from it.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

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
]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + ``os.replace``)."""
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
    atomic_write_bytes(path, text.encode())


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
    return buffer.getvalue()


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write arrays as ``.npz`` atomically; returns the SHA-256 of the written bytes."""
    data = npz_bytes(arrays)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """Load a ``.npz`` of plain arrays.

    Pickled objects (object arrays) are refused, never unpickled. Raises :class:`ValueError`
    naming ``path`` when the file holds pickled objects or is not a readable ``.npz``.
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
    return hashlib.sha256(path.read_bytes()).hexdigest()


def metrics_csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=METRIC_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buffer.getvalue()


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    """The rows of ``metrics.csv`` as dicts of strings."""
    with open(run_dir / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


class RunDirectory:
    """Paths and checkpoint I/O of one run directory."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    @property
    def config_path(self) -> Path:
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
        return self.root / "episodes" / f"{index:03d}.npz"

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

    def read_checkpoint(self) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]] | None:
        """The newest checkpoint generation that verifies, or ``None`` if there is none.

        ``checkpoint/`` is tried first, then ``checkpoint.prev/``; falling back emits a
        :class:`CheckpointWarning` naming the file that failed. Raises :class:`ValueError`
        (naming each file and its problem) when generations exist but none verifies.
        """
        problems: list[str] = []
        for folder in (self.checkpoint_dir, self.previous_checkpoint_dir):
            if not folder.exists():
                if folder == self.checkpoint_dir and self.previous_checkpoint_dir.exists():
                    problems.append(f"{folder}: missing")
                continue
            try:
                loaded = _read_generation(folder)
            except ValueError as exc:
                problems.append(str(exc))
                continue
            if problems:
                warnings.warn(
                    f"{problems[-1]}; resuming from the previous checkpoint {folder}",
                    CheckpointWarning,
                    stacklevel=2,
                )
            return loaded
        if problems:
            raise ValueError("no usable checkpoint: " + "; ".join(problems))
        return None


#: Version of the checkpoint layout written in ``state.json`` ("format"); 2 adds the
#: ``state_sha256`` checksum of ``state.json`` itself.
CHECKPOINT_FORMAT = 2


class CheckpointWarning(RuntimeWarning):
    """A checkpoint generation failed verification and an older one is used instead."""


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
    # Checkpoints of the first format (no "format" key) carry no checksum of state.json; in
    # the current one a damaged "format" or "state_sha256" key is itself detected.
    if "format" in state or "state_sha256" in state:
        if state.pop("state_sha256", None) != _state_digest(state):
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
