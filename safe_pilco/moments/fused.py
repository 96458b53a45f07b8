"""The fused C++ CPU kernel of :func:`safe_pilco.moments.se.exp_bilinear_sum` (optional).

``_fused.cpp`` (beside this file) computes the forward pass of ``_ExpBilinearSum`` and all its
vector-Jacobian ingredients in one pass over the rows, without the ``(rows, m)`` blocks of the
pure-torch path. It is compiled with :func:`torch.utils.cpp_extension.load` on first use and
cached on disk (in torch's extensions folder, ``$TORCH_EXTENSIONS_DIR`` or
``~/.cache/torch_extensions``, or under ``$SAFE_PILCO_BUILD_DIR`` when set), so later processes
only import it. Where it cannot be built (no C++ compiler, no ``ninja``, a failed build) or
``SAFE_PILCO_NO_FUSED=1`` is set, :func:`load_fused` returns ``None`` and the library uses the
pure-torch path (a warning with the reason is logged once).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

__all__ = [
    "build_seconds",
    "call_op",
    "compile_flags",
    "exp_bilinear_forward",
    "fused_available",
    "kernel_isa",
    "load_fused",
    "set_kernel_isa",
    "supports",
    "unavailable_reason",
]

#: Environment variable that disables the fused kernel when set to ``1`` (or ``true``/``yes``).
ENV_DISABLE = "SAFE_PILCO_NO_FUSED"
#: Environment variable naming the folder the kernel is built in (a subfolder per build flavour).
ENV_BUILD_DIR = "SAFE_PILCO_BUILD_DIR"

_SOURCE = Path(__file__).with_name("_fused.cpp")
#: All sources of the extension (``_fused.cpp`` holds the Python bindings).
_SOURCES = (_SOURCE, Path(__file__).with_name("_se_moments.cpp"))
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


def compile_flags() -> list[str]:
    """Compiler flags of the kernel.

    No ``-march=native`` (a cached build must run on any CPU of its flavour) and no ``-ffast-math``
    (it assumes finite values and, linked into a shared library by gcc < 13, turns on
    flush-to-zero for the whole process). The flags below let gcc vectorise the reductions and,
    through glibc's libmvec, ``exp`` in float32 and in the baseline (non-AVX2) build; the AVX2
    build has its own float64 ``exp`` (within 1 ulp of glibc's; see ``_fused.cpp``). Whatever
    the flags, gcc on x86-64 also compiles an AVX-512 copy of the ``(n, n)`` row pass, chosen at
    run time where the CPU has AVX-512 (see :func:`set_kernel_isa`).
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
        [*flags, torch.__version__, sys.version, str(_SOURCE.resolve()), sys.prefix]
    ).encode()
    digest = hashlib.sha256(
        b"".join(p.read_bytes() for p in (*_SOURCES, *_HEADERS)) + key
    ).hexdigest()[:10]
    flavour = "avx2" if "-mavx2" in flags else "base"
    return f"safe_pilco_fused_{flavour}_{digest}"


def _disabled() -> bool:
    return os.environ.get(ENV_DISABLE, "").strip().lower() in ("1", "true", "yes", "on")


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


#: A build lock older than this (seconds) is taken to be left by a killed build and removed.
STALE_LOCK_SECONDS = 300.0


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


def _clear_stale_lock(build_dir: Path, max_age: float = STALE_LOCK_SECONDS) -> None:
    """Wait for a build lock (``build_dir/lock``) to go; remove it once it is ``max_age`` old.

    torch's builder waits for that file forever, and a build that was killed leaves it behind.
    """
    lock = build_dir / "lock"
    while True:
        try:
            age = time.time() - lock.stat().st_mtime
        except FileNotFoundError:
            return
        if age > max_age:
            _log.warning("removing the stale build lock %s (%.0f s old)", lock, age)
            lock.unlink(missing_ok=True)
            return
        time.sleep(min(1.0, max_age - age + 0.01))


def _build_target(flags: list[str]) -> tuple[str, Path]:
    """The build's name for ``flags`` and the folder it is built into."""
    name = _extension_name(flags)
    return name, _build_directory(name)


def _build() -> ModuleType:
    from torch.utils import cpp_extension

    flags = compile_flags()
    name, build_dir = _build_target(flags)
    build_dir.mkdir(parents=True, exist_ok=True)
    _clear_stale_lock(build_dir)
    with _ninja_on_path():
        return cpp_extension.load(
            name=name,
            sources=[str(p) for p in _SOURCES],
            extra_cflags=flags,
            extra_ldflags=_openmp_flags(),
            build_directory=str(build_dir),
            verbose=False,
        )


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


def load_fused() -> ModuleType | None:
    """The compiled kernel module (built on the first call, then cached), or ``None``.

    ``None`` when ``SAFE_PILCO_NO_FUSED=1``, when no C++ compiler or ``ninja`` is found, or when
    the build or import fails; the reason is logged once (see :func:`unavailable_reason`). The
    outcome is decided once per process.
    """
    global _loaded, _module, _reason, _build_seconds
    if _loaded:
        return _module
    with _lock:
        if _loaded:
            return _module
        if _disabled():
            _reason = f"disabled by {ENV_DISABLE}"
            _log.info("safe_pilco fused kernel %s; using the pure-torch path", _reason)
        else:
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
            if _module is None:
                _log.warning(
                    "safe_pilco fused CPU kernel unavailable (%s); using the pure-torch path",
                    _reason,
                )
        _loaded = True
        return _module


def kernel_isa() -> str | None:
    """Instruction set of the ``(n, n)`` row pass in use: ``"avx512"``, ``"avx2"`` or
    ``"baseline"``; ``None`` when the kernel is unavailable."""
    module = load_fused()
    return None if module is None else str(module.kernel_isa())


def set_kernel_isa(request: str) -> str:
    """Choose the row pass's instruction set; returns the one now in use (see :func:`kernel_isa`).

    ``request``: ``"auto"`` (AVX-512 where the CPU and OS support it, else the build's flags),
    ``"default"`` (the build's flags: AVX2 or baseline) or ``"avx512"`` (``ValueError`` where the
    CPU lacks it). The choice holds for the process; results differ between the row passes only
    by rounding (their ``exp`` and summation orders differ).
    """
    if request not in ("auto", "default", "avx512"):
        raise ValueError(f"request: expected 'auto', 'default' or 'avx512', got {request!r}")
    module = load_fused()
    if module is None:
        raise RuntimeError(f"fused kernel unavailable: {_reason}")
    try:
        return str(module.set_kernel_isa(request))
    except RuntimeError as exc:
        raise ValueError(str(exc).splitlines()[0]) from None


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
    (``SAFE_PILCO_NO_FUSED``), or its library for this source, torch, Python and environment is in
    the build folder. Builds nothing and imports no kernel."""
    if _loaded or _disabled():
        return True
    name, folder = _build_target(compile_flags())
    return any((folder / f"{name}{suffix}").is_file() for suffix in (".so", ".pyd"))


def load_announced(say: Callable[[str], None]) -> ModuleType | None:
    """:func:`load_fused`, telling ``say`` when the kernel has to be compiled first (a few
    minutes), and then how long that took or why the kernel is unavailable; silent when
    :func:`is_built`. For the long-running entry points (the learning loop, the demo), so that
    the wait is explained and not counted in the first policy search's time."""
    if is_built():
        return load_fused()
    say(
        "building the fused C++ kernel (first use with this source, torch and Python: a few "
        "minutes; cached afterwards)"
    )
    module = load_fused()
    if module is not None:
        say(f"fused kernel built in {build_seconds():.0f} s")
    else:
        say(f"fused kernel unavailable ({unavailable_reason()}); using the pure-torch path")
    return module


def fused_available() -> bool:
    """Whether the fused kernel is (or can be built and) loaded; triggers the build."""
    return load_fused() is not None


def unavailable_reason() -> str | None:
    """Why :func:`load_fused` returned ``None`` (``None`` if it is loaded or not yet tried)."""
    return _reason


def build_seconds() -> float | None:
    """Seconds the first :func:`load_fused` of this process spent building or loading."""
    return _build_seconds


def supports(*tensors: Tensor | None) -> bool:
    """Whether the kernel handles these tensors: CPU, one floating dtype (float32/float64)."""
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
        raise RuntimeError(f"fused kernel unavailable: {_reason}")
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
    """
    module = load_fused()
    if module is None:
        raise RuntimeError(f"fused kernel unavailable: {_reason}")
    try:
        return getattr(module, name)(*args)
    except RuntimeError as exc:
        if "cholesky failed" in str(exc):
            raise torch.linalg.LinAlgError(str(exc).splitlines()[0]) from None
        raise
