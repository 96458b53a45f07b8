"""The fused C++ CPU kernel of :func:`safe_pilco.moments.se.exp_bilinear_sum` (optional).

``_fused.cpp`` (beside this file) computes the forward pass of ``_ExpBilinearSum`` and all its
vector-Jacobian ingredients in one pass over the rows, without the ``(rows, m)`` blocks of the
pure-torch path. It is compiled with :func:`torch.utils.cpp_extension.load` on first use and
cached on disk (in torch's extensions folder, ``$TORCH_EXTENSIONS_DIR`` or
``~/.cache/torch_extensions``, or under ``$SAFE_PILCO_BUILD_DIR`` when set), so later processes
only import it. Where it cannot be built (no C++ compiler, no ``ninja``, a failed build) or the
kernel setting is ``"torch"`` (:mod:`safe_pilco.settings`, e.g. ``SAFE_PILCO_NO_FUSED=1``),
:func:`load_fused` returns ``None`` and the library uses the pure-torch path (a warning with the
reason is logged once when it cannot be built; the setting ``"fused"`` raises
:class:`~safe_pilco.errors.KernelUnavailable` instead).

The kernel's parallel regions run as ``torch.get_num_threads()`` virtual threads on a team of
torch's OpenMP threads sized to the cores other processes leave free (``_team.cpp``; see
:func:`parallel_backend`): bit for bit the results of the full team, without its stalls on a
busy machine.

Several processes may need the kernel at once (a sweep, tests next to an experiment), and a
build can be killed. The first-use build is therefore made safe as follows (see
:func:`_build_locked`):

* **Lock.** The build of ``<root>/<name>`` is done while holding an OS lock (``fcntl.flock``)
  on ``<root>/<name>.lock``, which holds the builder's pid. The OS releases it when the holder
  exits or dies, so there is no timeout and no age heuristic: a process that finds it held
  waits, passively and for as long as the build takes, after saying once (through the logger,
  and through ``say`` when called by :func:`load_announced`) ``waiting for process <pid> to
  finish building the fused kernel in <root>/<name>``. The wait and the compiler's run are
  also shown as progress (:mod:`safe_pilco.progress`: a live line with the elapsed time on a
  terminal, a line every ~10 s in a log) where a reporter is set, as the ``safe-pilco``
  command does.
* **Temporary folder, atomic move.** The holder compiles into a fresh private folder
  ``<root>/<name>.building-XXXXXXXX`` (in a child Python process running torch's builder) and,
  only once that succeeded, renames the folder to ``<root>/<name>`` (one ``rename``). So
  ``<root>/<name>/<name>.so`` exists exactly when a build finished; nothing half-built is ever
  found there. The library is then imported from that final place. A holder first removes
  what killed builders left: their temporary folders of this build, an unfinished
  ``<root>/<name>`` (from an older in-place build) and torch's own ``lock`` file (stale by
  construction while the flock is held). When a builder is interrupted (or, on Linux,
  killed), its child stops ninja and the compilers too (see ``_COMPILE_SCRIPT``).

The lock needs ``fcntl`` (POSIX: Linux, macOS); where it is missing the build fails and the
kernel is reported unavailable.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from types import ModuleType
from typing import TypeVar

import torch
from torch import Tensor

from .. import progress as _progress
from .. import settings as _settings
from ..errors import KernelUnavailable

__all__ = [
    "build_seconds",
    "call_op",
    "compile_flags",
    "exp_bilinear_forward",
    "fused_available",
    "kernel_isa",
    "load_fused",
    "parallel_backend",
    "set_kernel_isa",
    "set_parallel_backend",
    "set_team_threads",
    "supports",
    "team_stats",
    "unavailable_reason",
]

#: Environment variable that disables the fused kernel when set to ``1`` (or ``true``/``yes``):
#: the kernel setting's older switch (:data:`safe_pilco.settings.ENV_NO_FUSED`).
ENV_DISABLE = _settings.ENV_NO_FUSED
#: Environment variable naming the folder the kernel is built in (a subfolder per build flavour).
ENV_BUILD_DIR = "SAFE_PILCO_BUILD_DIR"

_SOURCE = Path(__file__).with_name("_fused.cpp")
#: All sources of the extension (``_fused.cpp`` holds the Python bindings; ``_team.cpp`` runs
#: its OpenMP regions, controlled through ``ctypes``: see :func:`_team`).
_SOURCES = (
    _SOURCE,
    Path(__file__).with_name("_se_moments.cpp"),
    Path(__file__).with_name("_team.cpp"),
)
#: The OpenMP entry points of the extension's own code that the link redirects to ``_team.cpp``
#: (``--wrap``): ``#pragma omp parallel``, the thread number and count inside, and
#: ``at::in_parallel_region()``.
_WRAPPED = (
    "GOMP_parallel",
    "omp_get_num_threads",
    "omp_get_thread_num",
    "_ZN2at18in_parallel_regionEv",
)
#: Headers the sources include (hashed into the build's name with them).
_HEADERS = (Path(__file__).with_name("_fused_rows.h"), Path(__file__).with_name("_scratch.h"))
#: Environment variable choosing the row pass's instruction set at load: ``auto`` (the default:
#: AVX-512 where the CPU has it), ``default`` (the build's flags: AVX2 or baseline) or ``avx512``.
ENV_ISA = "SAFE_PILCO_KERNEL_ISA"
_log = logging.getLogger(__name__)
_lock = threading.Lock()
_loaded = False
_module: ModuleType | None = None
_reason: str | None = None
_build_seconds: float | None = None
#: Where :func:`load_fused` also tells what it waits for (set by :func:`load_announced`).
_announce: ContextVar[Callable[[str], None] | None] = ContextVar(
    "safe_pilco_fused_announce", default=None
)
#: Suffix of the built library (torch's ``LIB_EXT`` on POSIX systems).
_LIB_SUFFIX = ".so"
#: Infix of the temporary build folders: ``<root>/<name>.building-XXXXXXXX``.
_TEMP_INFIX = ".building-"
_T = TypeVar("_T")


def _simd_flags() -> list[str]:
    """``-mavx2 -mfma`` where torch reports an AVX2 (or AVX-512) x86 CPU, else nothing."""
    if torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        return ["-mavx2", "-mfma"]
    return []


def _openmp_flags() -> list[str]:
    """``-fopenmp`` where torch's intra-op parallelism is OpenMP (Linux builds): ``at::parallel_for``
    is inline code that runs serially unless the extension itself is compiled with OpenMP. The
    extension then links ``libgomp.so.1``, which resolves to the copy torch has already loaded."""
    if "OpenMP" in torch.__config__.parallel_info() and not sys.platform.startswith("darwin"):
        return ["-fopenmp"]
    return []


def link_flags() -> list[str]:
    """Linker flags of the kernel: with OpenMP (see :func:`_openmp_flags`) ``-fopenmp`` and one
    ``-Wl,--wrap=SYMBOL`` per entry of ``_WRAPPED``, so that the parallel regions of the
    extension's own ``at::parallel_for`` go through ``_team.cpp`` (virtual threads on a team
    sized to the free cores); torch's own regions are untouched."""
    openmp = _openmp_flags()
    return [*openmp, *(f"-Wl,--wrap={symbol}" for symbol in _WRAPPED)] if openmp else []


def compile_flags() -> list[str]:
    """Compiler flags of the kernel.

    No ``-march=native`` (a cached build must run on any CPU of its flavour) and no ``-ffast-math``
    (it assumes finite values and, linked into a shared library by gcc < 13, turns on
    flush-to-zero for the whole process). The flags below let gcc vectorise the reductions and,
    through glibc's libmvec, ``exp`` in float32 and in the baseline (non-AVX2) build; the AVX2
    build has its own float64 ``exp`` (within 1 ulp of glibc's; see ``_fused.cpp``). Whatever
    the flags, gcc on x86-64 also compiles an AVX-512 copy of the ``(n, n)`` row pass, chosen at
    run time where the CPU has AVX-512 (see :func:`set_kernel_isa`).

    Example:
        >>> flags = compile_flags()
        >>> "-O3" in flags, "-march=native" in flags, "-ffast-math" in flags  # portable, IEEE-safe
        (True, False, False)
    """
    return [
        "-O3",
        "-fno-math-errno",
        "-fno-trapping-math",
        "-fassociative-math",
        "-fno-signed-zeros",
        "-ffp-contract=fast",
        *_openmp_flags(),
        *_simd_flags(),
    ]


def _extension_name(flags: list[str]) -> str:
    """Name of the build: its flavour (SIMD flags) and a hash of the source, flags, torch and
    Python versions, the source's path and the environment (``sys.prefix``): a cached build is
    only reused for the same of each. torch's builder rebuilds in place whenever the source path
    or include folders differ, so two checkouts or venvs sharing one name would rebuild in turn."""
    key = " ".join(
        [*flags, *link_flags(), torch.__version__, sys.version, str(_SOURCE.resolve()), sys.prefix]
    ).encode()
    digest = hashlib.sha256(
        b"".join(p.read_bytes() for p in (*_SOURCES, *_HEADERS)) + key
    ).hexdigest()[:10]
    flavour = "avx2" if "-mavx2" in flags else "base"
    return f"safe_pilco_fused_{flavour}_{digest}"


def _disabled() -> bool:
    """Whether the kernel setting here is ``"torch"`` (:func:`safe_pilco.settings.kernel`)."""
    return _settings.kernel() == "torch"


def _ninja_dir() -> str | None:
    """A folder holding ``ninja`` when it is not on ``PATH``: the running Python's ``bin`` (a venv
    used without activating it) or that of PyPI's ``ninja`` package; ``None`` otherwise."""
    candidates = [Path(sys.executable).parent]
    try:
        import ninja  # PyPI's ninja wheel

        candidates.append(Path(ninja.BIN_DIR))
    except (ImportError, AttributeError):
        pass
    for folder in candidates:
        exe = folder / "ninja"
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(folder)
    return None


@contextmanager
def _ninja_on_path() -> Iterator[None]:
    """Put :func:`_ninja_dir` on ``PATH`` while building (torch's builder runs ``ninja``)."""
    folder = None if shutil.which("ninja") else _ninja_dir()
    if folder is None:
        yield
        return
    before = os.environ.get("PATH")
    os.environ["PATH"] = folder + os.pathsep + (before or "")
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("PATH", None)
        else:
            os.environ["PATH"] = before


def _missing_tool() -> str | None:
    """Why a build cannot start (no compiler or no ninja), or ``None``."""
    from torch.utils import cpp_extension

    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        return f"C++ compiler {compiler!r} not found"
    with _ninja_on_path():
        if not cpp_extension.is_ninja_available():
            return "ninja not found (pip install ninja)"
    return None


def _build_directory(name: str) -> Path:
    """``$SAFE_PILCO_BUILD_DIR/name``, else torch's folder for the extension ``name``."""
    from torch.utils import cpp_extension

    root = os.environ.get(ENV_BUILD_DIR)
    if root:
        return Path(root).expanduser() / name
    try:
        return Path(cpp_extension._get_build_directory(name, verbose=False))
    except AttributeError:  # private in torch; its public root is the fallback
        return Path(cpp_extension.get_default_build_root()) / name


def _build_target(flags: list[str]) -> tuple[str, Path]:
    """The build's name for ``flags`` and the folder it is built into."""
    name = _extension_name(flags)
    return name, _build_directory(name)


def _library_path(folder: Path, name: str | None = None) -> Path:
    """The library of the build ``name`` (default: the folder's name) in ``folder``."""
    return folder / f"{folder.name if name is None else name}{_LIB_SUFFIX}"


def _is_finished(build_dir: Path) -> bool:
    """Whether ``build_dir`` holds a finished build (its library only ever arrives with the
    folder's atomic move into place)."""
    return _library_path(build_dir).is_file()


def _lock_path(build_dir: Path) -> Path:
    """The lock file of the build ``build_dir``: ``<root>/<name>.lock``, beside the folder."""
    return build_dir.with_name(build_dir.name + ".lock")


def _say(message: str, say: Callable[[str], None] | None) -> None:
    """Log ``message`` and pass it to ``say`` when given (logged at INFO then, since ``say``
    shows it; at WARNING otherwise, so that a long wait is explained without any setup)."""
    _log.log(logging.INFO if say is not None else logging.WARNING, "%s", message)
    if say is not None:
        say(message)


def _holder(fd: int) -> str:
    """The process holding the lock whose file is open as ``fd``, as words (``process 1234``).

    The holder writes its pid right after taking the lock; a reader may come in between, so an
    empty file is read again for up to a second."""
    deadline = time.monotonic() + 1.0
    while True:
        text = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if text.isdigit():
            return f"process {text}"
        if time.monotonic() > deadline:
            return "another process"
        time.sleep(0.05)


def _try_lock(fd: int) -> bool:
    """Take the exclusive flock on ``fd`` if it is free; whether it was taken."""
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


@contextmanager
def _build_lock(build_dir: Path, say: Callable[[str], None] | None = None) -> Iterator[str | None]:
    """Hold the build's flock (``<root>/<name>.lock``) for the body; yields whom it waited for
    (``"process 1234"``), or ``None`` when it was free.

    Where another process holds it, one line says so (see :func:`_say`) and the wait is a
    blocking ``flock``: no timeout, since the OS releases the lock when its holder exits or
    dies, however long its build takes. The holder's pid is in the file while it holds it."""
    import fcntl

    path = _lock_path(build_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        waited_for = None
        if not _try_lock(fd):
            waited_for = _holder(fd)
            if not _try_lock(fd):
                _say(
                    f"waiting for {waited_for} to finish building the fused kernel in {build_dir}",
                    say,
                )
                label = f"waiting for {waited_for}'s build of the fused kernel"
                with _progress.task(label, heartbeat=True) as shown:
                    fcntl.flock(fd, fcntl.LOCK_EX)
                    shown.finish(quiet=say is not None)  # then load_announced says how long
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield waited_for
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock


def _remove_leftovers(build_dir: Path) -> None:
    """Remove what killed builds of ``build_dir`` left (only while holding its lock): their
    temporary folders and an unfinished ``build_dir`` (from an in-place build of an older
    version, or the empty folder torch's ``_get_build_directory`` makes)."""
    for folder in build_dir.parent.glob(build_dir.name + _TEMP_INFIX + "*"):
        _log.info("removing %s, left by a build that did not finish", folder)
        shutil.rmtree(folder, ignore_errors=True)
    if build_dir.is_dir() and not _is_finished(build_dir):
        if any(build_dir.iterdir()):
            _log.info("removing the unfinished build folder %s", build_dir)
        shutil.rmtree(build_dir)


def _compile_into_place(build_dir: Path, compile_fn: Callable[[Path], None]) -> None:
    """``compile_fn(folder)`` into a fresh temporary folder beside ``build_dir``; once it has
    left the library there, the folder becomes ``build_dir`` by one atomic rename. On any
    failure (or interruption) the temporary folder is removed and ``build_dir`` left absent."""
    name = build_dir.name
    folder = Path(tempfile.mkdtemp(prefix=name + _TEMP_INFIX, dir=build_dir.parent))
    try:
        folder.chmod(0o755)  # mkdtemp's is 0o700; the cache stays readable as torch's is
        compile_fn(folder)
        if not _library_path(folder, name).is_file():
            raise RuntimeError(f"the build left no {name}{_LIB_SUFFIX} in {folder}")
        os.replace(folder, build_dir)  # build_dir is absent or empty (see _remove_leftovers)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def _build_locked(
    build_dir: Path,
    compile_fn: Callable[[Path], None],
    load_fn: Callable[[Path], _T],
    say: Callable[[str], None] | None = None,
) -> _T:
    """``load_fn(library)`` of the finished build ``build_dir``, building it first if needed.

    A finished build (``build_dir/<name>.so``, ``name = build_dir.name``) is loaded at once.
    Otherwise, under the build's lock (see :func:`_build_lock`; a wait is announced through
    ``say``), and unless the process that held it finished the build meanwhile: the leftovers
    of killed builds are removed, ``compile_fn(folder)`` must leave ``<name>.so`` in the fresh
    temporary ``folder``, which is then moved into place (see :func:`_compile_into_place`). The
    library is loaded from ``build_dir`` while the lock is still held.
    """
    if _is_finished(build_dir):
        return load_fn(_library_path(build_dir))
    with _build_lock(build_dir, say) as waited_for:
        if not _is_finished(build_dir):
            if waited_for is not None:
                _say(f"{waited_for} left no finished build; building it here", say)
            _remove_leftovers(build_dir)
            # A live line (spinner, elapsed) on a terminal, a line every ~10 s in a log; the
            # final line only where load_announced does not say how long it took.
            with _progress.task("compiling the fused kernel", heartbeat=True) as shown:
                _compile_into_place(build_dir, compile_fn)
                shown.finish(quiet=say is not None)
        else:
            (build_dir / "lock").unlink(missing_ok=True)  # torch's, stale by construction
        return load_fn(_library_path(build_dir))


#: Run by a child Python process (argv: the keyword arguments of torch's builder as JSON, the
#: parent's pid): torch's builder, which also imports the library there (a check that it loads).
#: The child leads its own process group, with ninja; ninja runs each compiler in a group of its
#: own and stops them when it gets SIGTERM (not SIGKILL). When the parent dies the kernel sends
#: the child SIGTERM (``PR_SET_PDEATHSIG``, Linux), on which it sends SIGTERM to its group and
#: exits; so a killed builder leaves no compilers running beside the next build.
_COMPILE_SCRIPT = """
import ctypes, json, os, signal, sys
def stop(*_):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.killpg(0, signal.SIGTERM)
    os._exit(1)
signal.signal(signal.SIGTERM, stop)
try:
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
except (AttributeError, OSError):
    pass
if os.getppid() != int(sys.argv[2]):
    stop()
from torch.utils import cpp_extension
try:
    cpp_extension.load(**json.loads(sys.argv[1]))
except Exception as exc:
    sys.stderr.write(f"{type(exc).__name__}: {exc}")
    sys.exit(1)
"""


def _compile_extension(
    name: str, sources: list[Path], cflags: list[str], ldflags: list[str], folder: Path
) -> None:
    """Compile the extension ``name`` from ``sources`` into ``folder`` (``folder/<name>.so``).

    Torch's builder runs in a child Python process: it imports what it builds, and the library
    is to be imported from its final place only, after the move (a Python extension cannot be
    imported twice in one process from two paths). Its output is in the error of a failed build.
    The child, ninja and the compilers are stopped when this process is interrupted or dies.
    """
    kwargs = {
        "name": name,
        "sources": [str(p) for p in sources],
        "extra_cflags": cflags,
        "extra_ldflags": ldflags,
        "build_directory": str(folder),
        "verbose": False,
    }
    command = [sys.executable, "-c", _COMPILE_SCRIPT, json.dumps(kwargs), str(os.getpid())]
    with _ninja_on_path():
        child = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
    try:
        out, err = child.communicate()
    except BaseException:  # KeyboardInterrupt and the like: stop the whole build
        _stop_build(child)
        raise
    if child.returncode != 0:
        output = (err or out).strip()
        if len(output) > 6000:  # the error's start and the compiler's last words
            output = output[:1000] + "\n[...]\n" + output[-5000:]
        raise RuntimeError(f"compiling {name} failed (exit {child.returncode}): {output}")


def _stop_build(child: subprocess.Popen[str]) -> None:
    """Stop the build run by ``child`` (see ``_COMPILE_SCRIPT``): SIGTERM to its process group,
    which ninja passes on to the compilers; SIGKILL if it has not stopped after ten seconds."""
    try:
        os.killpg(child.pid, signal.SIGTERM)
        child.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        os.killpg(child.pid, signal.SIGKILL)
        child.wait()
    except ProcessLookupError:  # already gone
        child.wait()


def _import_library(name: str, library: Path) -> ModuleType:
    """Import the extension module ``name`` from ``library`` (its ``PyInit_<name>``: torch's
    builder compiles with ``-DTORCH_EXTENSION_NAME=<name>``, which the sources' ``PYBIND11_MODULE``
    uses)."""
    spec = importlib.util.spec_from_file_location(name, library)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {name} from {library}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _build_and_load(
    build_dir: Path,
    sources: list[Path],
    cflags: list[str],
    ldflags: list[str],
    say: Callable[[str], None] | None = None,
) -> ModuleType:
    """The extension ``build_dir.name`` from ``sources``, built (safely between processes, see
    :func:`_build_locked`) into ``build_dir`` unless it is there, then imported from there."""
    name = build_dir.name
    return _build_locked(
        build_dir,
        lambda folder: _compile_extension(name, sources, cflags, ldflags, folder),
        lambda library: _import_library(name, library),
        say,
    )


def _build() -> ModuleType:
    flags = compile_flags()
    _, build_dir = _build_target(flags)
    return _build_and_load(build_dir, list(_SOURCES), flags, link_flags(), _announce.get())


def _apply_isa_request(module: ModuleType) -> None:
    """Apply ``$SAFE_PILCO_KERNEL_ISA`` (when set) to a freshly loaded kernel; a value that is
    not understood, or ``avx512`` on a CPU without it, is reported and ``auto`` kept."""
    request = os.environ.get(ENV_ISA, "").strip().lower()
    if not request:
        return
    try:
        module.set_kernel_isa(request)
    except RuntimeError as exc:
        _log.warning("%s=%s ignored (%s); using 'auto'", ENV_ISA, request, str(exc).splitlines()[0])


def _start_sampling(module: ModuleType) -> None:
    """Take the first sample of the free cores (``_team.cpp``), so that the first regions of
    the kernel already have an estimate; a library without the controls is left alone."""
    try:
        sample = ctypes.CDLL(str(module.__file__)).safe_pilco_team_free_cores
        sample.restype = ctypes.c_double
        sample()
    except (OSError, AttributeError, TypeError) as exc:  # never break loading for it
        _log.debug("no free-core sampling: %s", exc)


def load_fused() -> ModuleType | None:
    """The compiled kernel module (built on the first call, then cached), or ``None``.

    ``None`` where the kernel setting is ``"torch"`` (:mod:`safe_pilco.settings`; e.g.
    ``SAFE_PILCO_NO_FUSED=1``: asked on every call, nothing is built or loaded then), when no
    C++ compiler or ``ninja`` is found, or when the build or import fails; the reason is logged
    once (see :func:`unavailable_reason`). Whether it can be built is decided once per process.

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):  # asked on every call: nothing is built or loaded
        ...     print(load_fused())
        None
    """
    global _loaded, _module, _reason, _build_seconds
    if _disabled():  # asked again each time: the setting may change
        return None
    if _loaded:
        return _module
    with _lock:
        if _loaded:
            return _module
        _reason = _missing_tool()
        if _reason is None:
            _log.info("loading the fused CPU kernel (built on first use: about two minutes)")
            start = time.perf_counter()
            try:
                _module = _build()
            except Exception as exc:  # a failed build must never break the library
                _reason = f"build failed: {type(exc).__name__}: {exc}"
            _build_seconds = time.perf_counter() - start
            if _module is not None:
                _apply_isa_request(_module)
                _start_sampling(_module)
        if _module is None:
            _log.warning(
                "safe_pilco fused CPU kernel unavailable (%s); using the pure-torch path",
                _reason,
            )
        _loaded = True
        return _module


def kernel_isa() -> str | None:
    """Instruction set of the ``(n, n)`` row pass in use: ``"avx512"``, ``"avx2"`` or
    ``"baseline"``; ``None`` when the kernel is unavailable.

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):
        ...     print(kernel_isa())
        None
    """
    module = load_fused()
    return None if module is None else str(module.kernel_isa())


def set_kernel_isa(request: str) -> str:
    """Choose the row pass's instruction set; returns the one now in use (see :func:`kernel_isa`).

    ``request``: ``"auto"`` (AVX-512 where the CPU and OS support it, else the build's flags),
    ``"default"`` (the build's flags: AVX2 or baseline) or ``"avx512"`` (``ValueError`` where the
    CPU lacks it). The choice holds for the process; results differ between the row passes only
    by rounding (their ``exp`` and summation orders differ).

    Example:
        >>> from safe_pilco import settings
        >>> set_kernel_isa("sse")  # checked before anything is loaded
        Traceback (most recent call last):
        ...
        ValueError: request: expected 'auto', 'default' or 'avx512', got 'sse'
        >>> with settings.kernel("torch"):
        ...     set_kernel_isa("auto")
        Traceback (most recent call last):
        ...
        safe_pilco.errors.KernelUnavailable: fused kernel unavailable: disabled by safe_pilco.settings.kernel('torch')
    """
    if request not in ("auto", "default", "avx512"):
        raise ValueError(f"request: expected 'auto', 'default' or 'avx512', got {request!r}")
    module = load_fused()
    if module is None:
        raise KernelUnavailable(f"fused kernel unavailable: {unavailable_reason()}")
    try:
        return str(module.set_kernel_isa(request))
    except RuntimeError as exc:
        raise ValueError(str(exc).splitlines()[0]) from None


_team_lib: ctypes.CDLL | None = None


def _team() -> ctypes.CDLL:
    """The controls of the kernel's OpenMP regions (``_team.cpp``: C functions of the loaded
    library, through :mod:`ctypes`); :class:`~safe_pilco.errors.KernelUnavailable` where the
    kernel is unavailable."""
    global _team_lib
    module = load_fused()
    if module is None:
        raise KernelUnavailable(f"fused kernel unavailable: {unavailable_reason()}")
    if _team_lib is None:
        lib = ctypes.CDLL(str(module.__file__))  # the loaded library: the same handle
        for name, res, args in (
            ("safe_pilco_team_wrapped", ctypes.c_int, []),
            ("safe_pilco_team_backend", ctypes.c_int, []),
            ("safe_pilco_team_set_backend", None, [ctypes.c_int]),
            ("safe_pilco_team_fixed", ctypes.c_int, []),
            ("safe_pilco_team_set_fixed", None, [ctypes.c_int]),
            ("safe_pilco_team_free_cores", ctypes.c_double, []),
            ("safe_pilco_team_last", ctypes.c_int, []),
            ("safe_pilco_team_regions", ctypes.c_int64, [ctypes.c_int]),
        ):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        _team_lib = lib
    return _team_lib


def parallel_backend() -> str | None:
    """How the parallel regions of the kernel's ``at::parallel_for`` run: ``"adaptive"`` (the
    default: as ``torch.get_num_threads()`` virtual threads claimed by a team of torch's OpenMP
    threads sized to the cores other processes leave free, down to the calling thread alone; see
    ``_team.cpp``), ``"openmp"`` (libgomp's team of ``torch.get_num_threads()``, as torch's own
    operations: the behaviour before issue 26) or ``"serial"`` (a build without OpenMP, whose
    ``at::parallel_for`` is torch's own); ``None`` when the kernel is unavailable.

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):
        ...     print(parallel_backend())
        None
    """
    if load_fused() is None:
        return None
    lib = _team()
    if not lib.safe_pilco_team_wrapped():
        return "serial"
    return "openmp" if lib.safe_pilco_team_backend() else "adaptive"


def set_parallel_backend(name: str) -> str:
    """Choose how the kernel's parallel regions run (see :func:`parallel_backend`); returns the
    backend now in use. Both give the same results bit for bit (each region's work is split
    among its ``torch.get_num_threads()`` thread numbers alike, whoever runs them); ``"openmp"``
    is for comparisons (``benchmarks/bench_threads.py``): every region waits for all its threads,
    which stalls it where another process takes a core.

    Example:
        >>> from safe_pilco import settings
        >>> set_parallel_backend("tbb")
        Traceback (most recent call last):
        ...
        ValueError: name: expected 'adaptive' or 'openmp', got 'tbb'
        >>> with settings.kernel("torch"):
        ...     set_parallel_backend("adaptive")
        Traceback (most recent call last):
        ...
        safe_pilco.errors.KernelUnavailable: fused kernel unavailable: disabled by safe_pilco.settings.kernel('torch')
    """
    if name not in ("adaptive", "openmp"):
        raise ValueError(f"name: expected 'adaptive' or 'openmp', got {name!r}")
    lib = _team()
    if lib.safe_pilco_team_wrapped():
        lib.safe_pilco_team_set_backend(0 if name == "adaptive" else 1)
    return str(parallel_backend())


def set_team_threads(threads: int | None) -> int | None:
    """Fix the real team of the kernel's regions under ``"adaptive"`` at ``threads`` (at most
    the region's virtual threads; for measurements and tests), or ``None``: sized to the free
    cores again (the default). Returns the previous value. Results do not depend on it.

    Example:
        >>> from safe_pilco import settings
        >>> set_team_threads(0)
        Traceback (most recent call last):
        ...
        ValueError: threads: expected an integer >= 1 or None, got 0
        >>> with settings.kernel("torch"):
        ...     set_team_threads(2)
        Traceback (most recent call last):
        ...
        safe_pilco.errors.KernelUnavailable: fused kernel unavailable: disabled by safe_pilco.settings.kernel('torch')
    """
    if threads is not None and (
        isinstance(threads, bool) or int(threads) != threads or threads < 1
    ):
        raise ValueError(f"threads: expected an integer >= 1 or None, got {threads!r}")
    lib = _team()
    before = int(lib.safe_pilco_team_fixed())
    lib.safe_pilco_team_set_fixed(0 if threads is None else int(threads))
    return before or None


def team_stats() -> dict[str, float | int | None]:
    """The kernel's regions so far: ``team_regions`` (run by a team of 2+ threads),
    ``serial_regions`` (regions of 2+ virtual threads the calling thread ran alone, the cores
    being busy), ``last_team`` (the team of the last such region) and ``free_cores`` (the cores
    the other processes left free over the last window of 0.1 s; ``None`` where unknown).

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):  # no kernel, no regions to count
        ...     team_stats()
        Traceback (most recent call last):
        ...
        safe_pilco.errors.KernelUnavailable: fused kernel unavailable: disabled by safe_pilco.settings.kernel('torch')
    """
    lib = _team()
    free = float(lib.safe_pilco_team_free_cores())
    return {
        "team_regions": int(lib.safe_pilco_team_regions(0)),
        "serial_regions": int(lib.safe_pilco_team_regions(1)),
        "last_team": int(lib.safe_pilco_team_last()),
        "free_cores": None if free < 0 else free,
    }


def pool_bytes() -> int:
    """Bytes the fused rollout keeps allocated between calls on this thread (its tensor pools,
    at most 64 MiB each for the forward and the backward); 0 when the kernel is not loaded."""
    module = _module if _loaded else None
    return 0 if module is None else int(module.rollout_pool_bytes())


def release_pools() -> int:
    """Free the tensors the fused rollout keeps between calls on this thread (its tensor pools;
    the next rollout allocates afresh); returns the bytes released, 0 when the kernel is not
    loaded. Results are unchanged."""
    module = _module if _loaded else None
    return 0 if module is None else int(module.release_rollout_pools())


def is_built() -> bool:
    """Whether :func:`load_fused` needs no compilation: the kernel is loaded already, disabled
    (``SAFE_PILCO_NO_FUSED``), or a finished build of it for this source, torch, Python and
    environment is in the build folder (a build in progress or one that was killed does not
    count). Builds nothing and imports no kernel."""
    if _loaded or _disabled():
        return True
    _, folder = _build_target(compile_flags())
    return _is_finished(folder)


def load_announced(say: Callable[[str], None]) -> ModuleType | None:
    """:func:`load_fused`, telling ``say`` when the kernel has to be compiled first (a few
    minutes), whom it waits for when another process is compiling it (``waiting for process
    1234 to finish building the fused kernel in <folder>``), and then how long that took or why
    the kernel is unavailable; silent when :func:`is_built`. For the long-running entry points
    (the learning loop, the demo), so that the wait is explained and not counted in the first
    policy search's time."""
    if is_built():
        return load_fused()
    say(
        "building the fused C++ kernel (first use with this source, torch and Python: a few "
        "minutes; cached afterwards)"
    )
    told: list[str] = []

    def tell(message: str) -> None:
        told.append(message)
        say(message)

    token = _announce.set(tell)
    try:
        module = load_fused()
    finally:
        _announce.reset(token)
    if module is not None:
        verb = "ready" if told else "built"  # told: it waited for another process's build
        say(f"fused kernel {verb} in {build_seconds():.0f} s")
    else:
        say(f"fused kernel unavailable ({unavailable_reason()}); using the pure-torch path")
    return module


def fused_available() -> bool:
    """Whether the fused kernel is (or can be built and) loaded; triggers the build.

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):  # the setting "torch" never builds: False
        ...     fused_available()
        False
    """
    return load_fused() is not None


def unavailable_reason() -> str | None:
    """Why :func:`load_fused` returns ``None`` (``None`` if it is loaded or not yet tried):
    ``disabled by <where the setting 'torch' comes from>`` (e.g. ``disabled by
    SAFE_PILCO_NO_FUSED``), or why it could not be built or loaded.

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):
        ...     unavailable_reason()
        "disabled by safe_pilco.settings.kernel('torch')"
    """
    if _disabled():
        return f"disabled by {_settings.kernel_source()}"
    return _reason


def build_seconds() -> float | None:
    """Seconds the first :func:`load_fused` of this process spent building or loading (and
    waiting for another process's build).

    Example:
        >>> seconds = build_seconds()  # None until load_fused() has run in this process
        >>> seconds is None or seconds >= 0
        True
    """
    return _build_seconds


def supports(*tensors: Tensor | None) -> bool:
    """Whether the kernel handles these tensors: CPU, one floating dtype (float32/float64).

    Example:
        >>> import torch
        >>> x = torch.zeros(2, dtype=torch.float64)
        >>> supports(x, None, x), supports(x, x.float())  # None is skipped; dtypes must agree
        (True, False)
        >>> supports(torch.zeros(2, dtype=torch.int64)), supports()
        (False, False)
    """
    present = [t for t in tensors if t is not None]
    if not present:
        return False
    dtype = present[0].dtype
    if dtype not in (torch.float32, torch.float64):
        return False
    return all(t.device.type == "cpu" and t.dtype == dtype for t in present)


def exp_bilinear_forward(
    U: Tensor,
    V: Tensor,
    s: Tensor,
    beta_a: Tensor,
    beta_b: Tensor,
    M: Tensor | None,
    need_u: bool,
    need_v: bool,
    need_s: bool,
    need_ba: bool,
    need_bb: bool,
    sym_pairs: int = 0,
) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None, Tensor | None, Tensor | None]:
    """Forward pass of ``_ExpBilinearSum`` by the fused kernel (which must be loadable).

    Shapes: ``U: (L, P, n, k)``, ``V: (L, P, m, k)``, ``s: (L, P, m)``, ``beta_a: (L, P, n)``,
    ``beta_b: (L, P, m)``, ``M: (Pd, n, m)``, ``(L, Pd, n, m)`` or ``None``.

    Returns ``(y, jac_u, jac_v, col_sum, jac_ba, q_t_beta_a)``: ``y: (L, P)``, ``∂y/∂U: (L, P, n,
    k)``, ``∂y/∂V: (L, P, m, k)``, ``∂y/∂s: (L, P, m)``, ``∂y/∂β_a: (L, P, n)``, ``∂y/∂β_b: (L, P,
    m)``, each ``None`` unless its ``need_*`` flag is set.

    ``sym_pairs``: the pairs ``p < sym_pairs`` have a symmetric ``G`` (``m == n``, ``U[i]·V[j] +
    s[j]`` symmetric in ``i, j`` in exact arithmetic, ``beta_a == beta_b``, ``M`` symmetric), so the
    kernel sweeps only half of each ``(n, n)`` block: half the exponentials and half of ``M``'s
    memory traffic. Only with ``need_v``, ``need_ba`` and ``need_bb`` false. The caller vouches
    for the symmetry; nothing checks it.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> U, V = torch.zeros(1, 2, 3, 1, dtype=torch.float64), torch.zeros(1, 2, 4, 1, dtype=torch.float64)
        >>> s, beta_a, beta_b = torch.zeros(1, 2, 4), torch.zeros(1, 2, 3), torch.zeros(1, 2, 4)
        >>> exp_bilinear_forward(U, V, s, beta_a, beta_b, None, True, False, False, False, False, sym_pairs=3)
        Traceback (most recent call last):
        ...
        ValueError: sym_pairs must be in [0, P = 2], got 3
        >>> with settings.kernel("torch"):
        ...     exp_bilinear_forward(U, V, s, beta_a, beta_b, None, True, False, False, False, False)
        Traceback (most recent call last):
        ...
        safe_pilco.errors.KernelUnavailable: fused kernel unavailable: disabled by safe_pilco.settings.kernel('torch')
    """
    n, m = U.shape[-2], V.shape[-2]
    if not 0 <= sym_pairs <= U.shape[1]:
        raise ValueError(f"sym_pairs must be in [0, P = {U.shape[1]}], got {sym_pairs}")
    if sym_pairs and (n != m or need_v or need_ba or need_bb):
        raise ValueError(
            "sym_pairs > 0 needs square blocks (U: (L, P, n, k), V: (L, P, m, k) with m == n; got "
            f"n = {n}, m = {m}) and only y, jac_u and col_sum (need_v, need_ba, need_bb false)"
        )
    module = load_fused()
    if module is None:
        raise KernelUnavailable(f"fused kernel unavailable: {unavailable_reason()}")
    empty = U.new_empty(0)
    y, jac_u, jac_v, col_sum, jac_ba, q_t_beta_a = module.exp_bilinear_forward(
        U.contiguous(),
        V.contiguous(),
        s.contiguous(),
        beta_a.contiguous(),
        beta_b.contiguous(),
        # M's (n, m) blocks are made contiguous in C++; its outer dims may be strided.
        empty if M is None else M,
        bool(need_u),
        bool(need_v),
        bool(need_ba),
        bool(need_bb),
        bool(need_s),
        int(sym_pairs),
    )
    return (
        y,
        jac_u if need_u else None,
        jac_v if need_v else None,
        col_sum if need_s else None,
        jac_ba if need_ba else None,
        q_t_beta_a if need_bb else None,
    )


def call_op(name: str, *args: object) -> object:
    """Call the compiled operation ``name`` (built on first use; it must be loadable).

    A failed Cholesky factorisation inside the operation (its ``RuntimeError`` says
    ``cholesky failed``) is raised as :class:`torch.linalg.LinAlgError` with the first line of
    the message, as torch's own factorisations do, so that callers handle both paths alike.

    Example:
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):
        ...     call_op("pilco_rollout_forward")
        Traceback (most recent call last):
        ...
        safe_pilco.errors.KernelUnavailable: fused kernel unavailable: disabled by safe_pilco.settings.kernel('torch')
    """
    module = load_fused()
    if module is None:
        raise KernelUnavailable(f"fused kernel unavailable: {unavailable_reason()}")
    try:
        return getattr(module, name)(*args)
    except RuntimeError as exc:
        if "cholesky failed" in str(exc):
            raise torch.linalg.LinAlgError(str(exc).splitlines()[0]) from None
        raise
