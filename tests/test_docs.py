"""The README and the documentation pages: their commands run, their links resolve, and the README
reads as a user's document.

Runnable blocks (the convention, also stated on docs/index.md): every fenced block of ``bash``
(or ``sh``) and ``python`` in README.md and docs/**/*.md runs, in the order of its page, unless
the line directly above its opening fence is one of these markers:

* ``<!-- no-run -->``: shown only (a measurement that writes benchmarks/results/, a cluster
  address, a sketch);
* ``<!-- slow -->``: run only with ``pytest -m slow`` (a whole experiment or sweep);
* ``<!-- install -->``: creates or changes an environment (``python3 -m venv``, ``pip``): run only
  by the newcomer test (tests/test_newcomer.py), in a fresh copy of the repository.

Each page's blocks share one fresh working folder (where ``experiments/`` and ``paper_figs/`` of
this checkout are linked, so commands may name them), so a later block may read what an earlier
one wrote; each python block runs in its own interpreter (a page's python blocks are complete
programs). Commands find ``safe-pilco`` and ``python`` of the interpreter running the tests.
Quick blocks are meant to cost well under 90 s together; whatever takes longer is marked slow.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MARKERS = ("no-run", "slow", "install")
RUNNABLE = {"bash": "bash", "sh": "bash", "python": "python"}
_FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<lang>[\w+-]*)[^\n]*$")
_MARKER = re.compile(r"^\s*<!--\s*(?P<name>[\w-]+)\s*-->\s*$")


@dataclass(frozen=True)
class Block:
    """One fenced code block of a Markdown page."""

    path: Path
    line: int  # 1-based line of the opening fence
    lang: str  # "bash" or "python" for runnable blocks, else the fence's info string
    code: str
    marker: str | None  # one of MARKERS, or None

    @property
    def runnable(self) -> bool:
        return self.lang in ("bash", "python") and self.marker != "no-run"

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path}:{self.line}"


def parse_blocks(text: str, path: Path = Path("<text>")) -> list[Block]:
    """The fenced code blocks of a Markdown text, with the marker line above each.

    Example:
        >>> page = "<!-- slow -->\\n```bash\\nsafe-pilco run x\\n```\\n\\n```toml\\na = 1\\n```\\n"
        >>> [(b.lang, b.marker, b.code) for b in parse_blocks(page)]
        [('bash', 'slow', 'safe-pilco run x\\n'), ('toml', None, 'a = 1\\n')]
    """
    lines = text.splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang = m["fence"], m["lang"].lower()
        start = i
        body: list[str] = []
        i += 1
        while i < len(lines) and not (
            lines[i].strip().startswith(fence[0] * len(fence))
            and set(lines[i].strip()) == {fence[0]}
        ):
            body.append(lines[i])
            i += 1
        if i >= len(lines):
            raise ValueError(f"{path}:{start + 1}: code block not closed")
        i += 1
        marker = None
        if start > 0 and (mm := _MARKER.match(lines[start - 1])):
            if mm["name"] not in MARKERS:
                raise ValueError(
                    f"{path}:{start}: unknown marker <!-- {mm['name']} --> (expected one of "
                    f"{', '.join(MARKERS)})"
                )
            marker = mm["name"]
        blocks.append(
            Block(path, start + 1, RUNNABLE.get(lang, lang), "\n".join(body) + "\n", marker)
        )
    return blocks


def pages() -> list[Path]:
    """README.md and every Markdown page of the documentation site."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def run_block(
    block: Block, cwd: Path, env: dict[str, str], *, python: str, timeout: float
) -> subprocess.CompletedProcess[str]:
    """Run one block (bash with ``-euo pipefail``, python as a script) in ``cwd``."""
    if block.lang == "python":
        script = cwd / f"_block_{block.path.stem}_{block.line}.py"
        script.write_text(block.code, encoding="utf-8")
        cmd = [python, script.name]
    else:
        cmd = ["bash", "-euo", "pipefail", "-c", block.code]
    return subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


def assert_ran(block: Block, result: subprocess.CompletedProcess[str]) -> None:
    assert result.returncode == 0, (
        f"{block.where()}: the {block.lang} block exited with {result.returncode}\n"
        f"--- block ---\n{block.code}--- stdout (tail) ---\n{result.stdout[-3000:]}\n"
        f"--- stderr (tail) ---\n{result.stderr[-3000:]}"
    )


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    env.setdefault("MPLBACKEND", "Agg")
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _workdir(tmp: Path) -> Path:
    for name in ("experiments", "paper_figs"):
        (tmp / name).symlink_to(ROOT / name, target_is_directory=True)
    return tmp


def _run_page(path: Path, *, slow: bool, tmp_path: Path) -> int:
    env = _environment()
    cwd = _workdir(tmp_path)
    ran = 0
    for block in parse_blocks(path.read_text(encoding="utf-8"), path):
        if not block.runnable or block.marker == "install":
            continue
        if block.marker == "slow" and not slow:
            continue
        result = run_block(
            block, cwd, env, python=sys.executable, timeout=3600.0 if slow else 300.0
        )
        assert_ran(block, result)
        ran += 1
    return ran


def _pages_with(kind: str) -> list[Path]:
    out = []
    for path in pages():
        blocks = [b for b in parse_blocks(path.read_text(encoding="utf-8"), path) if b.runnable]
        if kind == "quick" and any(b.marker is None for b in blocks):
            out.append(path)
        if kind == "slow" and any(b.marker == "slow" for b in blocks):
            out.append(path)
    return out


def _ids(paths: list[Path]) -> list[str]:
    return [str(p.relative_to(ROOT)) for p in paths]


# ----------------------------------------------------------------------------- the convention
def test_markers_choose_what_runs(tmp_path: Path) -> None:
    page = (
        "text\n\n```bash\necho quick > quick.txt\n```\n\n<!-- no-run -->\n```bash\nexit 3\n```\n"
        "\n<!-- slow -->\n```python\nopen('slow.txt', 'w').write('x')\n```\n\n<!-- install -->\n"
        "```bash\nexit 4\n```\n\n```text\nnot code\n```\n\n```python\n"
        "assert open('quick.txt').read() == 'quick\\n'\n```\n"
    )
    path = tmp_path / "page.md"
    path.write_text(page, encoding="utf-8")
    blocks = parse_blocks(page, path)
    assert [(b.lang, b.marker, b.runnable) for b in blocks] == [
        ("bash", None, True),
        ("bash", "no-run", False),
        ("python", "slow", True),
        ("bash", "install", True),
        ("text", None, False),
        ("python", None, True),
    ]
    work = tmp_path / "work"
    work.mkdir()
    assert _run_page(path, slow=False, tmp_path=work) == 2  # the two unmarked blocks, in order
    assert not (work / "slow.txt").exists()
    work2 = tmp_path / "work2"
    work2.mkdir()
    assert _run_page(path, slow=True, tmp_path=work2) == 3
    assert (work2 / "slow.txt").exists()


def test_a_failing_block_fails_with_its_place(tmp_path: Path) -> None:
    path = tmp_path / "bad.md"
    path.write_text("# bad\n\n```bash\nfalse\n```\n", encoding="utf-8")
    work = tmp_path / "work"
    work.mkdir()
    with pytest.raises(AssertionError, match=r"bad\.md:3: the bash block exited with 1"):
        _run_page(path, slow=False, tmp_path=work)


def test_unknown_markers_and_unclosed_blocks_are_errors() -> None:
    with pytest.raises(ValueError, match="unknown marker <!-- norun -->"):
        parse_blocks("<!-- norun -->\n```bash\nls\n```\n")
    with pytest.raises(ValueError, match="code block not closed"):
        parse_blocks("```python\nprint(1)\n")


# ------------------------------------------------------------------------------ the pages run
@pytest.mark.parametrize("path", _pages_with("quick"), ids=_ids(_pages_with("quick")))
def test_quick_blocks_run(path: Path, tmp_path: Path) -> None:
    assert _run_page(path, slow=False, tmp_path=tmp_path) > 0


@pytest.mark.slow
@pytest.mark.parametrize("path", _pages_with("slow"), ids=_ids(_pages_with("slow")))
def test_all_blocks_run(path: Path, tmp_path: Path) -> None:
    assert _run_page(path, slow=True, tmp_path=tmp_path) > 0


def test_the_readme_shows_runnable_examples() -> None:
    blocks = parse_blocks((ROOT / "README.md").read_text(encoding="utf-8"), ROOT / "README.md")
    python = [b for b in blocks if b.lang == "python" and b.marker is None]
    assert len(python) >= 2, "the README's PILCO and Safe-PILCO examples run in the default suite"
    assert any("SafePILCO" in b.code for b in python)


# ----------------------------------------------------------------------- what the pages say
def test_the_readmes_test_command_is_the_one_ci_runs() -> None:
    command = (
        "python3 -m venv .venv && .venv/bin/pip install -q -r requirements-test.txt && "
        ".venv/bin/python -m pytest -q"
    )
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert command in readme
    assert command in ci.splitlines(), ".ci/run runs the README's test command as one line"


#: What a development log leaves in a README: machine and CPU names, commit hashes, dates and
#: clock times, the project's own sessions and issues.
DEVELOPMENT_LOG = {
    "a machine name": re.compile(
        r"\b(Xeon|EPYC|Ryzen|Threadripper|Graviton|Intel|AMD|Core i[3579])\b", re.I
    ),
    "a commit hash": re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b"),
    "a date": re.compile(
        r"\b(19|20)\d\d-\d\d-\d\d\b|\b(Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Oct|Nov|Dec)[a-z]*\.? "
        r"\d{1,2},? (19|20)\d\d\b|\b\d{1,2} (Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Oct|Nov|Dec)[a-z]* "
        r"(19|20)\d\d\b"
    ),
    "a clock time": re.compile(r"\b\d\d:\d\d(:\d\d)?\s*(UTC|GMT)\b|\bUTC\b"),
    "the project's history": re.compile(
        r"\bsessions? \d+|\b(issue|stage|session) \d+'s\b|\bissue #?\d+\b|\bstage \d+\b", re.I
    ),
    "a shared-machine caveat": re.compile(r"other people's jobs|load average", re.I),
}


@pytest.mark.parametrize("what", sorted(DEVELOPMENT_LOG))
def test_the_readme_is_not_a_development_log(what: str) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    found = [m.group(0) for m in DEVELOPMENT_LOG[what].finditer(readme)]
    assert not found, f"README.md contains {what}: {found[:5]}"


@pytest.mark.parametrize(
    ("what", "sample"),
    [
        ("a machine name", "on the 2-core Xeon VM"),
        ("a commit hash", "at 90b9871's code"),
        ("a date", "since 2026-12-17"),
        ("a clock time", "08:18 UTC"),
        ("the project's history", "Issue 5's targets"),
        ("the project's history", "measured in session 2"),
        ("a shared-machine caveat", "shared with other people's jobs"),
    ],
)
def test_the_development_log_patterns_find_what_they_look_for(what: str, sample: str) -> None:
    assert DEVELOPMENT_LOG[what].search(sample)


def test_the_patterns_leave_ordinary_numbers_alone() -> None:
    ordinary = "SHA-256, 1e-11, 0.0149 s, T = 40, 2 cores, float64, seeds 0–4, ε = 0.05, 20–40×"
    assert not any(p.search(ordinary) for p in DEVELOPMENT_LOG.values())


_LINK = re.compile(r"!?\[[^\]]*\]\((?P<target>[^)\s]+)\)")


@pytest.mark.parametrize("path", pages(), ids=_ids(pages()))
def test_relative_links_resolve(path: Path) -> None:
    """Links and images to files of the repository exist (mkdocs checks the site's own pages
    too; this also covers the README, which is not part of the site)."""
    text = re.sub(r"```.*?```", "", path.read_text(encoding="utf-8"), flags=re.S)
    missing = []
    for m in _LINK.finditer(text):
        target = m["target"].split("#")[0]
        if not target or re.match(r"^[a-z]+:", target):
            continue
        if not (path.parent / target).exists():
            missing.append(target)
    assert not missing, f"{path.relative_to(ROOT)} links to missing files: {missing}"


def test_every_built_in_experiment_has_a_page_in_the_site() -> None:
    names = sorted(p.stem for p in (ROOT / "experiments").glob("*.toml"))
    nav = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    for name in names:
        page = ROOT / "docs" / "experiments" / f"{name}.md"
        assert page.exists(), f"no page docs/experiments/{name}.md"
        assert f"experiments/{name}.md" in nav, f"docs/experiments/{name}.md is not in the nav"
        assert f'--8<-- "experiments/{name}.toml"' in page.read_text(encoding="utf-8"), (
            f"docs/experiments/{name}.md does not include its configuration"
        )
