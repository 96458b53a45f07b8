"""Run directories: layout, atomic writes and checkpoints (no pickle anywhere).

Layout of a run directory::

    config.toml          the full configuration (written once, at the start)
    metrics.csv          one row per finished episode
    data.npz             every transition of the finished episodes
    episodes/NNN.npz     each episode's trajectory and, for learned episodes, its predictions
    checkpoint/          state.json (progress, metrics rows, checksums of the files beside it),
                         model.npz, controller.npz, normalizer.json

Every file is written to a temporary name and moved into place with ``os.replace`` (atomic on
POSIX). ``checkpoint/state.json`` is written last and lists the SHA-256 of the other checkpoint
files, so a checkpoint is either complete or ignored. Everything is plain arrays (``.npz`` loaded
with ``allow_pickle=False``), JSON or TOML: loading a run never executes code from it.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import tempfile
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
    """Load a ``.npz`` of plain arrays (pickled objects are refused)."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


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
        return self.root / "checkpoint"

    def episode_path(self, index: int) -> Path:
        return self.root / "episodes" / f"{index:03d}.npz"

    def write_checkpoint(
        self, state: dict[str, Any], arrays: dict[str, dict[str, np.ndarray]]
    ) -> None:
        """Write ``arrays[name]`` as ``checkpoint/name.npz``, then ``state.json`` with checksums."""
        checksums = {}
        for name, content in arrays.items():
            checksums[f"{name}.npz"] = atomic_write_npz(
                self.checkpoint_dir / f"{name}.npz", content
            )
        state = dict(state, checksums=checksums)
        atomic_write_text(self.checkpoint_dir / "state.json", json.dumps(state, indent=1))

    def read_checkpoint(self) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]] | None:
        """The last complete checkpoint, or ``None`` if there is none.

        Raises :class:`ValueError` when a file does not match the checksum in ``state.json``.
        """
        state_path = self.checkpoint_dir / "state.json"
        if not state_path.exists():
            return None
        try:
            state = json.loads(state_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{state_path}: corrupted checkpoint state ({exc})") from exc
        arrays = {}
        for filename, digest in state.get("checksums", {}).items():
            path = self.checkpoint_dir / filename
            if not path.exists() or sha256(path) != digest:
                raise ValueError(f"{path}: missing or does not match its checksum in state.json")
            arrays[filename.removesuffix(".npz")] = load_npz(path)
        return state, arrays
