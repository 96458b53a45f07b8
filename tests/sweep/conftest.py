"""Fixtures of the sweep tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from _sweep_helpers import TEST_ENVS


@pytest.fixture
def sweep_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The test environment's module on sys.path (spawned workers inherit it) and the pure-torch
    moment matching in every worker (no waiting on a C++ build; the sweep does not depend on it)."""
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "sweep_test_envs.py").write_text(TEST_ENVS)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("SAFE_PILCO_NO_FUSED", "1")
    return folder
