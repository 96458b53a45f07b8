"""A newcomer's first hour, as a slow test: a fresh copy of the repository, a fresh virtual
environment, and every command of README.md run top to bottom.

The copy holds what a clone of this working tree would: the files git tracks and the untracked
files it does not ignore (``git ls-files --cached --others --exclude-standard``), so uncommitted
work is tested too. The README's blocks run in the copy's root in order, under the markers of
tests/test_docs.py: ``install`` blocks included (they create ``.venv`` and install into it),
``no-run`` ones left out. After the first block, ``safe-pilco`` and ``python`` resolve to the
copy's ``.venv``; nothing of this checkout's environment is on the ``PATH``.

It takes long (package installs, the README's own test command runs the default suite in the
copy), so it runs only with ``pytest -m slow``. The compiled kernel's cache is the user's usual
one (torch's extension folder): a build of the same sources is reused, as on a second clone.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_docs import ROOT, assert_ran, parse_blocks, run_block

pytestmark = pytest.mark.slow


def copy_working_tree(dest: Path) -> int:
    """Copy the files a clone of this working tree would hold into ``dest``; returns how many."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    count = 0
    for rel in filter(None, listed.split("\0")):
        src = ROOT / rel
        if not src.is_file():  # tracked but deleted in the working tree, or a submodule
            continue
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)
        count += 1
    return count


def _clean_environment(clone: Path) -> dict[str, str]:
    """The user's environment without this checkout's virtual environment, the clone's first."""
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    ours = {str(ROOT / ".venv" / "bin"), str(Path(sys.executable).parent)}
    path = [p for p in env.get("PATH", "").split(os.pathsep) if p and p not in ours]
    env["PATH"] = os.pathsep.join([str(clone / ".venv" / "bin"), *path])
    env.setdefault("MPLBACKEND", "Agg")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def test_the_readme_top_to_bottom_in_a_fresh_copy(tmp_path: Path) -> None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout to know which files a clone holds")
    clone = tmp_path / "safe_pilco"
    assert copy_working_tree(clone) > 0
    assert not (clone / ".venv").exists()
    readme = clone / "README.md"
    blocks = [b for b in parse_blocks(readme.read_text(encoding="utf-8"), readme) if b.runnable]
    assert blocks[0].marker == "install", "the README starts with its install commands"
    env = _clean_environment(clone)
    for block in blocks:
        python = str(clone / ".venv" / "bin" / "python")
        result = run_block(block, clone, env, python=python, timeout=7200.0)
        assert_ran(block, result)
    assert (clone / "runs" / "mountain-car-seed0" / "metrics.csv").exists()
