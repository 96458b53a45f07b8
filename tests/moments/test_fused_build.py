"""The first-use build of the fused kernel between processes (``fused._build_locked``).

One process builds, under an OS lock (``flock`` on ``<root>/<name>.lock``), into a private
temporary folder that is renamed into place once the build succeeded; the others wait, say whom
they wait for, and load the same finished build; a killed builder leaves nothing that is taken
for a finished build. The lock, rename, wait and kill logic is driven in real subprocesses with
a fake compile step (a few seconds each, mostly importing torch); a tiny real extension goes
through torch's builder, the move and the import (about 20 s); a real builder killed mid-compile
stops its compilers (about 10 s); the real kernel built by three processes at once is ``slow``
(a few minutes).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pytest

from safe_pilco.moments import fused

#: A child process: ``load_announced`` with the compile and import steps replaced by fakes (the
#: lock, the temporary folder, the move and the waiting are the real ones). argv: the events
#: file, the start signal (a file), the mode (``build``, or ``hang``: hang while "compiling"),
#: and how many other processes must be seen waiting before the fake compile finishes.
FAKE_CHILD = textwrap.dedent(
    """
    import json, logging, os, sys, time
    from pathlib import Path
    from types import SimpleNamespace

    logging.basicConfig(level=logging.INFO, format="LOG %(message)s", stream=sys.stderr)
    from safe_pilco.moments import fused

    events, go, mode, others = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])

    def event(text):
        with events.open("a") as f:
            f.write(json.dumps([os.getpid(), text]) + "\\n")

    def said_waiting():
        told = [json.loads(line)[1] for line in events.read_text().splitlines()]
        return sum(t.startswith("said waiting for process") for t in told)

    def compile_extension(name, sources, cflags, ldflags, folder):
        event(f"compile {folder}")
        (folder / f"{name}.so").write_text("half")  # what a killed build may leave behind
        if mode == "hang":
            time.sleep(600)
        deadline = time.monotonic() + 60
        while said_waiting() < others and time.monotonic() < deadline:
            time.sleep(0.02)
        (folder / f"{name}.so").write_text(f"built by {os.getpid()}")
        event("compiled")

    def import_library(name, library):
        return SimpleNamespace(name=name, text=library.read_text(), path=str(library))

    def say(message):
        print(message, flush=True)
        event("said " + message)

    assert callable(getattr(fused, "_compile_extension", None)), "no injectable compile step"
    fused._compile_extension = compile_extension
    fused._import_library = import_library
    fused._missing_tool = lambda: None
    event("ready")
    while not go.exists():
        time.sleep(0.01)
    module = fused.load_announced(say)
    print("LOADED", json.dumps(None if module is None else vars(module)), flush=True)
    print("REASON", fused.unavailable_reason(), flush=True)
    """
)

#: A child process building a tiny real extension through the real path (torch's builder in a
#: child, the move, the import). argv: the build folder, the source, the start signal, the events.
REAL_CHILD = textwrap.dedent(
    """
    import json, os, sys, time
    from pathlib import Path

    from safe_pilco.moments import fused

    build_dir, source, go, events = map(Path, sys.argv[1:5])

    def event(text):
        with events.open("a") as f:
            f.write(json.dumps([os.getpid(), text]) + "\\n")

    real_compile = fused._compile_extension

    def compile_extension(name, sources, cflags, ldflags, folder):
        event(f"compile {folder}")
        real_compile(name, sources, cflags, ldflags, folder)

    fused._compile_extension = compile_extension
    event("ready")
    while not go.exists():
        time.sleep(0.01)
    module = fused._build_and_load(build_dir, [source], [], [], say=print)
    print("LOADED", module.__name__, module.__file__, module.add(2, 3), flush=True)
    """
)

#: A tiny extension: pybind11 only (compiles in seconds), linked against torch by its builder.
TINY_SOURCE = textwrap.dedent(
    """
    #include <pybind11/pybind11.h>
    static int add(int a, int b) { return a + b; }
    PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("add", &add); }
    """
)


#: A tiny extension on torch's full header (its compilation alone takes half a minute or more).
HEAVY_SOURCE = textwrap.dedent(
    """
    #include <torch/extension.h>
    static int add(int a, int b) { return a + b; }
    PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("add", &add); }
    """
)


def _env(build_root: Path) -> dict[str, str]:
    """The children's environment: the kernel enabled, built under ``build_root``, one thread."""
    env = {k: v for k, v in os.environ.items() if k not in (fused.ENV_DISABLE, fused.ENV_ISA)}
    env.update({fused.ENV_BUILD_DIR: str(build_root), "OMP_NUM_THREADS": "1"})
    return env


def _events(path: Path) -> list[tuple[int, str]]:
    if not path.exists():
        return []
    pairs = (json.loads(line) for line in path.read_text().splitlines())
    return [(int(pid), str(text)) for pid, text in pairs]


def _wait_for(
    condition: Callable[[], bool],
    what: str,
    timeout: float = 120.0,
    children: Sequence[subprocess.Popen[str]] = (),
) -> None:
    """Wait for ``condition``; fail after ``timeout`` or as soon as one of ``children`` failed."""
    deadline = time.monotonic() + timeout
    while not condition():
        for child in children:
            if child.poll() not in (None, 0):
                out, err = child.communicate()
                raise AssertionError(f"child {child.pid} failed waiting for {what}:\n{out}\n{err}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _start(script: str, args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", script, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(child: subprocess.Popen[str], timeout: float = 120.0) -> tuple[str, str]:
    try:
        out, err = child.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        child.kill()
        out, err = child.communicate()
        raise AssertionError(f"child {child.pid} timed out:\n{out}\n{err}") from None
    assert child.returncode == 0, f"child {child.pid} failed:\n{out}\n{err}"
    return out, err


@contextmanager
def _children() -> Iterator[list[subprocess.Popen[str]]]:
    """Children started in the body, killed at the end if still running (a failed test)."""
    started: list[subprocess.Popen[str]] = []
    try:
        yield started
    finally:
        for child in started:
            if child.poll() is None:
                child.kill()
                child.communicate()


def _kernel_build_dir(monkeypatch: pytest.MonkeyPatch, build_root: Path) -> Path:
    """The kernel's build folder under ``build_root`` (what the children compute)."""
    monkeypatch.setenv(fused.ENV_BUILD_DIR, str(build_root))
    return fused._build_target(fused.compile_flags())[1]


def _fresh_is_built(env: dict[str, str]) -> bool:
    """``fused.is_built()`` in a fresh process (this one may have the kernel loaded)."""
    script = "from safe_pilco.moments import fused; print('BUILT', fused.is_built())"
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return "BUILT True" in done.stdout


def _loaded(out: str) -> dict[str, str]:
    line = next(line for line in out.splitlines() if line.startswith("LOADED "))
    return json.loads(line.removeprefix("LOADED "))


def _leftovers(build_dir: Path) -> list[Path]:
    return sorted(build_dir.parent.glob(build_dir.name + fused._TEMP_INFIX + "*"))


@pytest.mark.parametrize("processes", [2, 3])
def test_processes_starting_together_build_once_and_share_the_build(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, processes: int
) -> None:
    """Started together in a fresh build folder: one compiles (into a temporary folder, moved
    into place), the others say whom they wait for, wait, and load the same finished build."""
    root, events, go = tmp_path / "builds", tmp_path / "events", tmp_path / "go"
    build_dir = _kernel_build_dir(monkeypatch, root)
    others = processes - 1
    args = [str(events), str(go), "build", str(others)]
    with _children() as children:
        children += [_start(FAKE_CHILD, args, _env(root)) for _ in range(processes)]
        _wait_for(
            lambda: sum(t == "ready" for _, t in _events(events)) == processes,
            "ready",
            children=children,
        )
        go.touch()
        outputs = {child.pid: _finish(child) for child in children}

    compiles = [(pid, t) for pid, t in _events(events) if t.startswith("compile ")]
    assert len(compiles) == 1, compiles
    builder, temp_folder = compiles[0][0], Path(compiles[0][1].removeprefix("compile "))
    assert temp_folder.parent == root and temp_folder.name.startswith(build_dir.name + ".building-")
    assert not temp_folder.exists()  # moved into place
    library = build_dir / f"{build_dir.name}.so"
    assert library.read_text() == f"built by {builder}"
    waiting = f"waiting for process {builder} to finish building the fused kernel in {build_dir}"
    for pid, (out, err) in outputs.items():
        assert _loaded(out) == {
            "name": build_dir.name,
            "text": f"built by {builder}",
            "path": str(library),
        }
        said = out.splitlines()[:-2]
        assert said[0].startswith("building the fused C++ kernel (first use")
        if pid == builder:
            assert len(said) == 2 and said[1].startswith("fused kernel built in "), said
            assert "waiting" not in err
        else:
            assert len(said) == 3 and said[1] == waiting, said
            assert said[2].startswith("fused kernel ready in "), said
            assert f"LOG {waiting}" in err.splitlines()
    assert _leftovers(build_dir) == []
    assert fused._lock_path(build_dir).read_text() == ""  # released (and its pid cleared)
    assert _fresh_is_built(_env(root))


def test_killed_builder_leaves_nothing_taken_for_a_finished_build(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A builder killed (SIGKILL) while it "compiles" leaves only its temporary folder, holding a
    library file: ``is_built()`` stays false, the process that waited for it rebuilds, removes
    the leftover and loads its own build."""
    root, events, go = tmp_path / "builds", tmp_path / "events", tmp_path / "go"
    build_dir = _kernel_build_dir(monkeypatch, root)
    go.touch()
    with _children() as children:
        hung = _start(FAKE_CHILD, [str(events), str(go), "hang", "0"], _env(root))
        children.append(hung)
        _wait_for(
            lambda: any(t.startswith("compile ") for _, t in _events(events)),
            "compile",
            children=children,
        )
        temp_folder = Path(
            next(t for _, t in _events(events) if t.startswith("compile ")).removeprefix("compile ")
        )
        assert (temp_folder / f"{build_dir.name}.so").read_text() == "half"
        assert not build_dir.exists() and not _fresh_is_built(_env(root))

        waiter = _start(FAKE_CHILD, [str(events), str(go), "build", "0"], _env(root))
        children.append(waiter)
        waiting = f"said waiting for process {hung.pid} to finish building the fused kernel in"
        _wait_for(
            lambda: any(t.startswith(waiting) for _, t in _events(events)),
            "waiting",
            children=children,
        )
        time.sleep(0.3)
        assert waiter.poll() is None  # still waiting: the lock is held however old it is
        hung.send_signal(signal.SIGKILL)
        hung.wait()
        out, _ = _finish(waiter)

    told = [t for pid, t in _events(events) if pid == waiter.pid]
    assert f"said process {hung.pid} left no finished build; building it here" in told
    assert sum(t.startswith("compile ") for t in told) == 1
    library = build_dir / f"{build_dir.name}.so"
    assert _loaded(out)["text"] == f"built by {waiter.pid}" == library.read_text()
    assert not temp_folder.exists() and _leftovers(build_dir) == []
    assert _fresh_is_built(_env(root))


@contextmanager
def _held_lock(build_dir: Path, pid: str) -> Iterator[None]:
    """Hold the build's lock as another builder would (its pid in the file)."""
    path = fused._lock_path(build_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, f"{pid}\n".encode())
        yield
    finally:
        os.close(fd)


def _no_compile(folder: Path) -> None:
    raise AssertionError(f"compiled into {folder}")


@pytest.mark.parametrize("with_say", [True, False], ids=["say", "log-only"])
def test_waiting_is_announced_once_and_a_build_finished_meanwhile_is_loaded(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, with_say: bool
) -> None:
    """While another process holds the lock, one line says whom the wait is for (passed to
    ``say`` and logged at INFO; logged at WARNING without ``say``); a build it finished in the
    meantime is loaded without compiling, and torch's stale ``lock`` file in it removed."""
    build_dir = tmp_path / "root" / "ext_x"
    said: list[str] = []
    result: list[str] = []

    def build() -> None:
        result.append(
            fused._build_locked(
                build_dir, _no_compile, Path.read_text, said.append if with_say else None
            )
        )

    waiting = f"waiting for process 4242 to finish building the fused kernel in {build_dir}"
    with caplog.at_level(logging.INFO, logger=fused.__name__), _held_lock(build_dir, "4242"):
        thread = threading.Thread(target=build, daemon=True)
        thread.start()
        _wait_for(lambda: any(r.getMessage() == waiting for r in caplog.records), "the message")
        time.sleep(0.5)
        assert thread.is_alive() and not result
        temp = build_dir.with_name("ext_x.building-other")
        temp.mkdir()
        (temp / "ext_x.so").write_text("finished elsewhere")
        (temp / "lock").touch()
        os.replace(temp, build_dir)
    thread.join(10)
    assert result == ["finished elsewhere"]
    assert said == ([waiting] if with_say else [])
    records = [r for r in caplog.records if r.getMessage() == waiting]
    assert [r.levelno for r in records] == [logging.INFO if with_say else logging.WARNING]
    assert not (build_dir / "lock").exists()


def test_a_finished_build_is_loaded_without_the_lock(tmp_path: Path) -> None:
    build_dir = tmp_path / "ext_y"
    build_dir.mkdir()
    (build_dir / "ext_y.so").write_text("cached")
    with _held_lock(build_dir, "4242"):  # a build of it in progress elsewhere does not matter
        assert fused._build_locked(build_dir, _no_compile, Path.read_text) == "cached"


def test_leftovers_are_removed_and_a_failed_build_leaves_none(tmp_path: Path) -> None:
    """Under the lock the temporary folders of killed builds and an unfinished in-place folder
    (torch's ``lock`` file and objects, no library) go; a failed or empty build leaves no
    folder behind and the lock free; a good one is moved into place."""
    build_dir = tmp_path / "ext_z"
    killed = tmp_path / "ext_z.building-killed"
    killed.mkdir()
    (killed / "ext_z.so").write_text("half")
    build_dir.mkdir()
    (build_dir / "lock").touch()
    (build_dir / "part.o").write_text("object")
    other = tmp_path / "ext_zz.building-live"  # another build's: not this lock's to remove
    other.mkdir()
    seen: list[Path] = []

    def fail(folder: Path) -> None:
        seen.append(folder)
        (folder / "ext_z.so").write_text("partial")
        raise RuntimeError("simulated compiler error")

    with pytest.raises(RuntimeError, match="simulated compiler error"):
        fused._build_locked(build_dir, fail, Path.read_text)
    assert not killed.exists() and not build_dir.exists() and not seen[0].exists()
    assert other.exists()
    with pytest.raises(RuntimeError, match=r"the build left no ext_z\.so"):
        fused._build_locked(build_dir, lambda folder: None, Path.read_text)
    assert _leftovers(build_dir) == [] and not build_dir.exists()

    def good(folder: Path) -> None:
        (folder / "ext_z.so").write_text("good")

    assert fused._build_locked(build_dir, good, Path.read_text) == "good"
    assert (build_dir / "ext_z.so").read_text() == "good" and _leftovers(build_dir) == []
    with _held_lock(build_dir, str(os.getpid())):  # the lock was released
        pass


def test_tiny_real_extension_built_once_moved_and_loaded_by_two_processes(tmp_path: Path) -> None:
    """The real path with a tiny extension: torch's builder in a child process compiles it into
    a temporary folder, which is moved into place; both processes import it from there (the
    module named as the build, ``PyInit_<name>``), and so does a third, later one."""
    source, go, events = tmp_path / "tiny.cpp", tmp_path / "go", tmp_path / "events"
    source.write_text(TINY_SOURCE)
    name = f"safe_pilco_tiny_{os.getpid()}"
    build_dir = tmp_path / "builds" / name
    args = [str(build_dir), str(source), str(go), str(events)]
    with _children() as children:
        children += [_start(REAL_CHILD, args, _env(tmp_path)) for _ in range(2)]
        _wait_for(
            lambda: sum(t == "ready" for _, t in _events(events)) == 2, "ready", children=children
        )
        go.touch()
        outputs = {child.pid: _finish(child, timeout=300) for child in children}
    compiles = [(pid, t) for pid, t in _events(events) if t.startswith("compile ")]
    assert len(compiles) == 1, compiles
    temp_folder = Path(compiles[0][1].removeprefix("compile "))
    assert temp_folder.name.startswith(name + ".building-") and not temp_folder.exists()
    library = build_dir / f"{name}.so"
    for pid, (out, _) in outputs.items():
        assert f"LOADED {name} {library} 5" in out.splitlines()
        waited = f"waiting for process {compiles[0][0]} to finish building the fused kernel in"
        assert (waited in out) == (pid != compiles[0][0]), out
    later = subprocess.run(
        [sys.executable, "-c", REAL_CHILD, *args],
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert later.returncode == 0, later.stderr
    assert f"LOADED {name} {library} 5" in later.stdout.splitlines()
    assert sum(t.startswith("compile ") for _, t in _events(events)) == 1  # not rebuilt


def test_a_failed_real_compile_says_why_and_leaves_no_folder(tmp_path: Path) -> None:
    """A source that does not compile: the error names the extension and carries the
    compiler's message; no build folder is left, and the lock is free again."""
    source = tmp_path / "broken.cpp"
    source.write_text("int broken( {\n")
    build_dir = tmp_path / "builds" / "safe_pilco_broken"
    with pytest.raises(RuntimeError, match="compiling safe_pilco_broken failed") as error:
        fused._build_and_load(build_dir, [source], [], [])
    assert "Error building extension 'safe_pilco_broken'" in str(error.value)
    assert "broken.cpp:1:" in str(error.value)
    assert not build_dir.exists() and _leftovers(build_dir) == []
    with _held_lock(build_dir, str(os.getpid())):
        pass


def _processes_in(folder: Path) -> list[int]:
    """Processes whose working folder is ``folder`` (ninja and the compilers of a build)."""
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cwd = os.readlink(proc / "cwd")
            except OSError:
                continue
            if cwd.removesuffix(" (deleted)") == str(folder):
                found.append(int(proc.name))
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG and /proc")
def test_killing_a_real_builder_stops_its_compilers(tmp_path: Path) -> None:
    """A builder killed with SIGKILL while torch's builder compiles: its child, ninja and the
    compiler stop within seconds too (they would otherwise go on for half a minute or more,
    using the CPU beside the next build)."""
    source, go, events = tmp_path / "heavy.cpp", tmp_path / "go", tmp_path / "events"
    source.write_text(HEAVY_SOURCE)
    build_dir = tmp_path / "builds" / f"safe_pilco_tiny_kill_{os.getpid()}"
    go.touch()
    with _children() as children:
        child = _start(
            REAL_CHILD, [str(build_dir), str(source), str(go), str(events)], _env(tmp_path)
        )
        children.append(child)
        _wait_for(
            lambda: any(t.startswith("compile ") for _, t in _events(events)),
            "compile",
            children=children,
        )
        temp_folder = Path(
            next(t for _, t in _events(events) if t.startswith("compile ")).removeprefix("compile ")
        )
        _wait_for(lambda: bool(_processes_in(temp_folder)), "the compilers", 60, children=children)
        child.send_signal(signal.SIGKILL)
        child.wait()
    _wait_for(lambda: not _processes_in(temp_folder), "the compilers to stop", timeout=3)
    assert not build_dir.exists()


@pytest.mark.slow
def test_three_processes_build_the_real_kernel_once(tmp_path: Path) -> None:
    """The real kernel, three processes started together in a fresh build folder: one compiles,
    two wait and say so; all three load the same build and run it."""
    script = textwrap.dedent(
        """
        import sys, time
        from pathlib import Path
        import torch
        from safe_pilco.moments import fused
        go = Path(sys.argv[1])
        Path(sys.argv[2]).touch()
        while not go.exists():
            time.sleep(0.01)
        module = fused.load_announced(print)
        assert module is not None, fused.unavailable_reason()
        print("LOADED", module.__file__, fused.kernel_isa(), flush=True)
        """
    )
    go = tmp_path / "go"
    env = _env(tmp_path / "builds")
    with _children() as children:
        for i in range(3):
            children.append(_start(script, [str(go), str(tmp_path / f"ready{i}")], env))
        _wait_for(
            lambda: all((tmp_path / f"ready{i}").exists() for i in range(3)),
            "ready",
            children=children,
        )
        go.touch()
        outputs = [_finish(child, timeout=1800) for child in children]
    loaded = {next(x for x in out.splitlines() if x.startswith("LOADED")) for out, _ in outputs}
    assert len(loaded) == 1, loaded
    built = [out for out, _ in outputs if "fused kernel built in" in out]
    waited = [out for out, _ in outputs if "to finish building the fused kernel in" in out]
    assert len(built) == 1 and len(waited) == 2, outputs
    assert all("fused kernel ready in" in out for out in waited)
