"""Tests of safe_pilco.experiment.run_directory: checkpoint generations, crash safety, corruption fallback, no pickle."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from safe_pilco.errors import RunDirectoryError
from safe_pilco.experiment import run_directory as runs
from safe_pilco.experiment.run_directory import CheckpointWarning, RunDirectory, load_npz


def _write_generation(run: RunDirectory, gen: int) -> None:
    arrays = {
        "model": {"w": np.full((3, 2), float(gen)), "gen": np.array(gen)},
        "controller": {"theta": np.arange(4.0) + gen},
    }
    run.write_checkpoint({"gen": gen, "rows": [{"episode": i} for i in range(gen)]}, arrays)


def _gen_of(loaded) -> int:
    state, arrays = loaded
    gen = int(state["gen"])
    assert int(arrays["model"]["gen"]) == gen
    np.testing.assert_array_equal(arrays["model"]["w"], np.full((3, 2), float(gen)))
    np.testing.assert_array_equal(arrays["controller"]["theta"], np.arange(4.0) + gen)
    return gen


class _Payload:
    """Unpickling this object creates ``path``: the proof that code from a file ran."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (pathlib.Path.touch, (self.path,))


def test_generations_rotate_and_the_newest_is_read(tmp_path: Path) -> None:
    run = RunDirectory(tmp_path)
    assert run.read_checkpoint() is None
    for gen in (1, 2, 3):
        _write_generation(run, gen)
    assert _gen_of(run.read_checkpoint()) == 3
    assert json.loads((run.previous_checkpoint_dir / "state.json").read_text())["gen"] == 2
    assert not (tmp_path / "checkpoint.new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint", "checkpoint.prev"]


@pytest.mark.parametrize(
    "damage",
    ["flip_model", "truncate_model", "delete_model", "garbage_state", "truncate_state", "no_dir"],
)
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path: Path, damage: str) -> None:
    run = RunDirectory(tmp_path)
    _write_generation(run, 1)
    _write_generation(run, 2)
    model = run.checkpoint_dir / "model.npz"
    state = run.checkpoint_dir / "state.json"
    if damage == "flip_model":
        data = bytearray(model.read_bytes())
        data[len(data) // 2] ^= 0x01
        model.write_bytes(bytes(data))
    elif damage == "truncate_model":
        model.write_bytes(model.read_bytes()[:50])
    elif damage == "delete_model":
        model.unlink()
    elif damage == "garbage_state":
        state.write_bytes(b"\xff\x00 not json")
    elif damage == "truncate_state":
        state.write_text(state.read_text()[:20])
    else:
        shutil.rmtree(run.checkpoint_dir)
    expected_name = (
        "checkpoint" if damage == "no_dir" else ("state.json" if "state" in damage else "model.npz")
    )
    with pytest.warns(CheckpointWarning, match=expected_name) as record:
        loaded = run.read_checkpoint()
    assert "checkpoint.prev" in str(record[0].message)
    assert _gen_of(loaded) == 1


def test_no_usable_generation_is_an_error_naming_the_files(tmp_path: Path) -> None:
    run = RunDirectory(tmp_path)
    _write_generation(run, 1)
    _write_generation(run, 2)
    for folder in (run.checkpoint_dir, run.previous_checkpoint_dir):
        (folder / "controller.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="no usable checkpoint") as info:
        run.read_checkpoint()
    assert "checkpoint/controller.npz" in str(info.value)
    assert "checkpoint.prev/controller.npz" in str(info.value)


def test_interrupted_write_at_every_step_leaves_a_complete_generation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Fault injection: the k-th file-system step of ``write_checkpoint`` raises (k = 0, 1, ...).

    Every atomic file move, folder rename and folder removal is a step. After the fault the
    reader must return generation 2 (old) or 3 (new), never an error or a mixture, and the next
    write must succeed.
    """
    real_replace, real_rmtree = os.replace, shutil.rmtree
    k = 0
    while True:
        root = tmp_path / f"k{k}"
        run = RunDirectory(root)
        _write_generation(run, 1)
        _write_generation(run, 2)
        steps = 0

        def failing(real, *args, _k=k, **kwargs):
            nonlocal steps
            steps += 1
            if steps == _k + 1:
                raise OSError(f"injected fault at step {_k}")
            return real(*args, **kwargs)

        monkeypatch.setattr(os, "replace", lambda *a, **kw: failing(real_replace, *a, **kw))
        monkeypatch.setattr(shutil, "rmtree", lambda *a, **kw: failing(real_rmtree, *a, **kw))
        try:
            _write_generation(run, 3)
            finished = True
        except OSError as exc:
            assert f"step {k}" in str(exc)
            finished = False
        monkeypatch.setattr(os, "replace", real_replace)
        monkeypatch.setattr(shutil, "rmtree", real_rmtree)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CheckpointWarning)
            gen = _gen_of(run.read_checkpoint())
        assert gen == 3 if finished else gen in (2, 3)
        _write_generation(run, 4)
        assert _gen_of(run.read_checkpoint()) == 4
        if finished:
            break
        k += 1
    # 3 files + the final state.json moves, removal of prev, 2 renames
    assert k >= 6


def test_pickled_objects_are_refused_and_never_executed(tmp_path: Path) -> None:
    marker = tmp_path / "code-ran"
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.array([_Payload(marker)], dtype=object))
    with pytest.raises(ValueError, match=r"bad\.npz: refused: it holds pickled Python objects"):
        load_npz(bad)
    assert not marker.exists()
    # Inside a checkpoint whose checksums were forged to match the malicious file.
    run = RunDirectory(tmp_path / "run")
    _write_generation(run, 1)
    _write_generation(run, 2)
    model = run.checkpoint_dir / "model.npz"
    shutil.copyfile(bad, model)
    state_path = run.checkpoint_dir / "state.json"
    state = json.loads(state_path.read_text())
    state["checksums"]["model.npz"] = runs.sha256(model)
    state["state_sha256"] = runs._state_digest(state)  # a forger can recompute every checksum
    state_path.write_text(json.dumps(state))
    with pytest.warns(CheckpointWarning, match=r"model\.npz: refused"):
        assert _gen_of(run.read_checkpoint()) == 1
    shutil.rmtree(run.previous_checkpoint_dir)
    with pytest.raises(ValueError, match=r"model\.npz: refused"):
        run.read_checkpoint()
    assert not marker.exists()


def test_checksum_table_cannot_name_files_outside_the_checkpoint(tmp_path: Path) -> None:
    run = RunDirectory(tmp_path / "run")
    _write_generation(run, 1)
    outside = tmp_path / "outside.npz"
    runs.atomic_write_npz(outside, {"x": np.zeros(2)})
    state_path = run.checkpoint_dir / "state.json"
    state = json.loads(state_path.read_text())
    state["checksums"]["../../outside.npz"] = runs.sha256(outside)
    state["state_sha256"] = runs._state_digest(state)
    state_path.write_text(json.dumps(state))
    with pytest.raises(ValueError, match="refused file name"):
        run.read_checkpoint()


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated zip", b"plain text"])
def test_unreadable_npz_is_a_value_error_naming_the_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"x\.npz: (not a|refused: not an \.npz archive)"):
        load_npz(path)


def test_single_npy_array_is_not_an_npz(tmp_path: Path) -> None:
    path = tmp_path / "x.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.arange(3.0))
    with pytest.raises(ValueError, match=r"x\.npz: not a valid \.npz"):
        load_npz(path)


@pytest.mark.parametrize(
    "downgrade",
    ["remove_both", "remove_checksum", "claim_format_1", "claim_format_2_without_checksum"],
)
def test_a_state_without_its_checksum_is_refused_not_read_as_an_older_format(
    tmp_path: Path, downgrade: str
) -> None:
    """Deleting ``format`` and ``state_sha256`` (or claiming an older format) must not skip the
    checksum: the edited generation is refused, the previous one used, and with none left the
    read fails naming the file."""
    run = RunDirectory(tmp_path)
    _write_generation(run, 1)
    _write_generation(run, 2)
    path = run.checkpoint_dir / "state.json"
    state = json.loads(path.read_text())
    state["rows"].append({"episode": 99})  # the edit that the checksum would have caught
    if downgrade == "remove_both":
        del state["format"], state["state_sha256"]
    elif downgrade == "remove_checksum":
        del state["state_sha256"]
    elif downgrade == "claim_format_1":
        state["format"] = 1
        state["state_sha256"] = runs._state_digest(state)
    else:
        state["format"] = 2
        del state["state_sha256"]
    path.write_text(json.dumps(state))
    with pytest.warns(CheckpointWarning, match=r"checkpoint/state\.json: refused"):
        assert _gen_of(run.read_checkpoint()) == 1
    shutil.rmtree(run.previous_checkpoint_dir)
    with pytest.raises(ValueError, match=r"no usable checkpoint: .*state\.json: refused"):
        run.read_checkpoint()


def test_a_checkpoint_of_format_2_is_still_read(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Checksummed checkpoints of the previous format stay readable."""
    monkeypatch.setattr(runs, "CHECKPOINT_FORMAT", 2)
    run = RunDirectory(tmp_path)
    _write_generation(run, 1)
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _gen_of(run.read_checkpoint()) == 1


def test_a_generation_the_caller_cannot_use_falls_back(tmp_path: Path) -> None:
    run = RunDirectory(tmp_path)
    _write_generation(run, 1)
    _write_generation(run, 2)

    def use(state, arrays):
        if state["gen"] == 2:
            raise ValueError("episodes/001.npz: does not match its checksum")
        return state["gen"]

    with pytest.warns(CheckpointWarning, match=r"episodes/001\.npz.*checkpoint\.prev"):
        assert run.read_checkpoint(use) == 1


def test_first_difference_names_the_first_differing_key_path() -> None:
    a = {"name": "x", "seed": 1, "model": {"maxiter": 10, "floor": 1.0}, "c": [{"r": 1}]}
    assert runs.first_difference(a, a) is None
    assert runs.first_difference(a, {**a, "seed": 2}) == ("seed", 1, 2)
    assert runs.first_difference(a, {**a, "model": {"maxiter": 10, "floor": 1}}) is None
    assert runs.first_difference(a, {**a, "model": {"maxiter": 11, "floor": 2.0}}) == (
        "model.maxiter",
        10,
        11,
    )
    assert runs.first_difference(a, {**a, "c": [{"r": 2}]}) == ("c[0].r", 1, 2)
    assert runs.first_difference(a, {**a, "c": []}) == ("c", [{"r": 1}], [])
    assert runs.first_difference({"b": True}, {"b": 1}) == ("b", True, 1)
    assert runs.first_difference(a, {**a, "new": 1}) == ("new", "<absent>", 1)


@contextlib.contextmanager
def _lock_held_by_another_process(root: Path) -> Iterator[int]:
    """A child process holds the run lock of ``root`` meanwhile; yields its pid. The child is
    SIGKILLed at the end (no clean-up runs in it)."""
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import time; from safe_pilco.experiment.run_directory import RunLock; "
         f"RunLock({str(root)!r}).acquire(); print('held', flush=True); time.sleep(600)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()


def test_the_run_lock_is_exclusive_and_released_by_process_death(tmp_path: Path) -> None:
    with _lock_held_by_another_process(tmp_path) as pid:
        with pytest.raises(RunDirectoryError, match=rf"in use by another .* \(pid {pid}\)"):
            runs.RunLock(tmp_path).acquire()
    with runs.RunLock(tmp_path) as lock:
        assert lock.owner() == str(os.getpid())


def test_a_run_directory_whose_owner_is_writing_its_first_files_is_in_use(tmp_path: Path) -> None:
    """While the owner holds the lock and its config.toml is still a temporary file, another
    process is told the directory is in use (it used to call it 'not a run directory')."""
    with _lock_held_by_another_process(tmp_path) as pid:
        (tmp_path / ".config.toml.x1y2.tmp").write_text("half written")
        with pytest.raises(RunDirectoryError, match=rf"in use by another .* \(pid {pid}\)"):
            RunDirectory(tmp_path).prepare()
    with pytest.raises(RunDirectoryError, match="not empty and not a run directory"):
        RunDirectory(tmp_path).prepare()  # no owner any more: a folder that holds no run


def test_resuming_a_run_whose_owner_has_not_written_its_config_yet_is_in_use(
    tmp_path: Path,
) -> None:
    """``resume`` reads config.toml first: before the owner has written it, the directory is
    in use (not 'not a run directory'), and nothing is created."""
    with _lock_held_by_another_process(tmp_path) as pid:
        before = sorted(p.name for p in tmp_path.iterdir())
        with pytest.raises(RunDirectoryError, match=rf"in use by another .* \(pid {pid}\)"):
            RunDirectory(tmp_path).read_config()
        assert sorted(p.name for p in tmp_path.iterdir()) == before
    with pytest.raises(RunDirectoryError, match=r"not a run directory \(no config.toml\)"):
        RunDirectory(tmp_path).read_config()
