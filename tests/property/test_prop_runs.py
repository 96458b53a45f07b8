"""Properties of checkpoint loading (safe_pilco.experiment.run_directory) under random damage.

Random byte flips, truncations and garbage in any checkpoint file of either generation: the
reader returns an intact generation (the newest undamaged one; a warning names the damaged file
when it falls back) or raises ValueError, never another exception, never a mixture of
generations.
"""

from __future__ import annotations

import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco.experiment.run_directory import CheckpointWarning, RunDirectory

FILES = ["state.json", "model.npz", "controller.npz"]


def _write(run: RunDirectory, gen: int) -> None:
    run.write_checkpoint(
        {"gen": gen, "rows": [{"episode": i, "cost": 0.1 * i} for i in range(gen)]},
        {"model": {"w": np.full((2, 2), float(gen))}, "controller": {"t": np.arange(3.0) * gen}},
    )


_TEMPLATE: list[Path] = []


def _template() -> Path:
    """Two checkpoint generations written once (kept for the session)."""
    if not _TEMPLATE:
        root = Path(tempfile.mkdtemp(prefix="safe-pilco-ckpt-"))
        run = RunDirectory(root)
        _write(run, 1)
        _write(run, 2)
        _TEMPLATE.append(root)
    return _TEMPLATE[0]


damage = st.tuples(
    st.sampled_from(["checkpoint", "checkpoint.prev"]),
    st.sampled_from(FILES),
    st.sampled_from(["flip", "truncate", "garbage", "delete", "append"]),
    st.integers(0, 2**16),
)


@given(damages=st.lists(damage, min_size=1, max_size=3))
def test_damaged_checkpoints_are_detected(damages):
    with tempfile.TemporaryDirectory() as tmp:
        for folder in ("checkpoint", "checkpoint.prev"):  # a copy: no fsync per example
            shutil.copytree(_template() / folder, Path(tmp) / folder)
        run = RunDirectory(tmp)
        original = {
            (f, n): (Path(tmp) / f / n).read_bytes()
            for f in ("checkpoint", "checkpoint.prev")
            for n in FILES
        }
        for folder, name, how, seed in damages:
            path = Path(tmp) / folder / name
            if not path.exists():
                continue
            data = bytearray(path.read_bytes())
            rng = np.random.default_rng(seed)
            if how == "flip" and data:
                data[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))
            elif how == "truncate":
                data = data[: int(rng.integers(0, len(data)))] if data else data
            elif how == "garbage":
                data = bytearray(rng.integers(0, 256, int(rng.integers(0, 64))).astype(np.uint8))
            elif how == "append":
                data += b"\0"
            if how == "delete":
                path.unlink()
            else:
                path.write_bytes(bytes(data))
        damaged = {
            f
            for (f, n), before in original.items()
            if not (Path(tmp) / f / n).exists() or (Path(tmp) / f / n).read_bytes() != before
        }
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                loaded = run.read_checkpoint()
            except ValueError as exc:
                assert damaged == {"checkpoint", "checkpoint.prev"}, exc
                assert "no usable checkpoint" in str(exc)
                return
        state, arrays = loaded
        gen = state["gen"]
        expected = 1 if "checkpoint" in damaged else 2
        assert gen == expected
        assert state["rows"] == [{"episode": i, "cost": 0.1 * i} for i in range(gen)]
        np.testing.assert_array_equal(arrays["model"]["w"], np.full((2, 2), float(gen)))
        np.testing.assert_array_equal(arrays["controller"]["t"], np.arange(3.0) * gen)
        fallback = [w for w in caught if issubclass(w.category, CheckpointWarning)]
        assert bool(fallback) == (gen == 1)
        if fallback:
            assert any(n in str(fallback[0].message) for n in FILES)


def test_a_damaged_file_that_is_still_valid_json_is_detected(tmp_path: Path) -> None:
    run = RunDirectory(tmp_path)
    _write(run, 1)
    _write(run, 2)
    path = run.checkpoint_dir / "state.json"
    path.write_text(path.read_text().replace('"gen": 2', '"gen": 3'))
    with pytest.warns(CheckpointWarning, match="state.json: does not match its own checksum"):
        state, _ = run.read_checkpoint()
    assert state["gen"] == 1
