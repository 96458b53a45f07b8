"""Library-wide settings: which implementation runs the moment matching (the fast path).

``kernel`` chooses, for every operation that has a fused C++ CPU implementation (the whole PILCO
rollout and step, :func:`~safe_pilco.moments.se.se_moment_match_factor`, the ``(n, n)`` pass of
:func:`~safe_pilco.moments.se.exp_bilinear_sum`; see :mod:`safe_pilco.moments.fused`):

* ``"auto"`` (the default): the fused kernel wherever it applies (CPU float32/float64 tensors,
  an RBF controller and SE GP, ...), built on first use; the pure-torch path for everything it
  does not apply to, and everywhere when it cannot be built (no compiler, a failed build: the
  reason is logged once);
* ``"fused"``: the same, except that the kernel must be available: an operation it applies to
  raises :class:`~safe_pilco.errors.KernelUnavailable` (with the reason) when it cannot be built
  or loaded, instead of falling back. Inputs it does not apply to still take the torch path;
* ``"torch"``: the pure-torch path everywhere (the reference); no C++ is built or loaded, and
  :func:`safe_pilco.moments.fused.load_fused` returns ``None``.

Each operation reads the setting once, where it chooses its implementation (one dispatch point
per operation, :func:`use_fused`); the outermost operation that applies runs fused (a rollout is
one fused operation, not a loop of fused steps).

Where the value comes from, first match wins:

1. the innermost ``with kernel(...)`` block around the code (a :class:`contextvars.ContextVar`:
   it applies to the thread, or asyncio task, that runs the block; threads started inside the
   block see the process-wide value);
2. the process-wide value set by :func:`set_kernel`;
3. the environment: ``SAFE_PILCO_KERNEL=auto|fused|torch``, else ``SAFE_PILCO_NO_FUSED=1``
   (also ``true``/``yes``/``on``; the older switch) meaning ``"torch"``, else ``"auto"``. It is
   read when the value is needed, so it also reaches the processes a sweep or a test starts.

The instruction set of the fused kernel's row pass is a choice within ``"fused"``/``"auto"``:
``SAFE_PILCO_KERNEL_ISA`` and :func:`safe_pilco.moments.fused.set_kernel_isa`.

Example:
    >>> from safe_pilco import settings
    >>> settings.kernel() in ("auto", "fused", "torch")  # the default: from the environment
    True
    >>> with settings.kernel("torch"):
    ...     settings.kernel()
    'torch'
    >>> before = settings.set_kernel("torch")  # process-wide; returns the value it replaces
    >>> settings.kernel()
    'torch'
    >>> with settings.kernel("auto"):  # a block overrides it
    ...     settings.kernel()
    'auto'
    >>> _ = settings.set_kernel(None)  # back to the environment's default
    >>> settings.kernel("fast")
    Traceback (most recent call last):
    ...
    ValueError: kernel: expected 'auto', 'fused' or 'torch', got 'fast'
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from contextvars import ContextVar
from typing import Literal, cast, overload

from .errors import KernelUnavailable

__all__ = [
    "KERNELS",
    "KernelName",
    "kernel",
    "kernel_from_environment",
    "kernel_source",
    "set_kernel",
    "use_fused",
]

KernelName = Literal["auto", "fused", "torch"]
#: The values of :func:`kernel`.
KERNELS: tuple[KernelName, ...] = ("auto", "fused", "torch")
#: Environment variable giving the default of :func:`kernel`.
ENV_KERNEL = "SAFE_PILCO_KERNEL"
#: The older environment switch: ``1`` (``true``, ``yes``, ``on``) means ``"torch"``.
ENV_NO_FUSED = "SAFE_PILCO_NO_FUSED"

_block: ContextVar[KernelName | None] = ContextVar("safe_pilco_kernel", default=None)
_process: KernelName | None = None


def _checked(name: object, what: str = "kernel") -> KernelName:
    if name not in KERNELS:
        raise ValueError(f"{what}: expected 'auto', 'fused' or 'torch', got {name!r}")
    return cast(KernelName, name)


def kernel_from_environment() -> KernelName:
    """The default of :func:`kernel`: ``$SAFE_PILCO_KERNEL``, else ``"torch"`` where
    ``$SAFE_PILCO_NO_FUSED`` is set true, else ``"auto"``. ``ValueError`` for a value of
    ``SAFE_PILCO_KERNEL`` that is none of the three.

    Example:
        >>> import os
        >>> saved = os.environ.get(ENV_KERNEL)
        >>> os.environ[ENV_KERNEL] = "Torch"  # case and spaces are ignored
        >>> kernel_from_environment()
        'torch'
        >>> if saved is None:
        ...     del os.environ[ENV_KERNEL]
        ... else:
        ...     os.environ[ENV_KERNEL] = saved
    """
    value = os.environ.get(ENV_KERNEL, "").strip().lower()
    if value:
        return _checked(value, ENV_KERNEL)
    if os.environ.get(ENV_NO_FUSED, "").strip().lower() in ("1", "true", "yes", "on"):
        return "torch"
    return "auto"


@contextmanager
def _kernel_block(name: KernelName) -> Iterator[KernelName]:
    token = _block.set(name)
    try:
        yield name
    finally:
        _block.reset(token)


@overload
def kernel() -> KernelName: ...
@overload
def kernel(name: str) -> AbstractContextManager[KernelName]: ...
def kernel(name: str | None = None) -> KernelName | AbstractContextManager[KernelName]:
    """``kernel()``: the implementation in use here (see the module's docstring for where it
    comes from). ``kernel(name)``: a context manager running its block with ``name``
    (``"auto"``, ``"fused"`` or ``"torch"``; ``ValueError`` for anything else), restored after.

    Example:
        >>> with kernel("torch"):
        ...     kernel()
        'torch'
        >>> kernel("quick")
        Traceback (most recent call last):
        ...
        ValueError: kernel: expected 'auto', 'fused' or 'torch', got 'quick'
    """
    if name is None:
        block = _block.get()
        if block is not None:
            return block
        return _process if _process is not None else kernel_from_environment()
    return _kernel_block(_checked(name))


def kernel_source() -> str:
    """Where the value of :func:`kernel` in use here comes from, in words (for messages):
    ``"safe_pilco.settings.kernel('torch')"`` (a block), ``"safe_pilco.settings.set_kernel
    ('torch')"``, ``"SAFE_PILCO_KERNEL=torch"``, ``"SAFE_PILCO_NO_FUSED"`` or ``"the default"``.

    Example:
        >>> with kernel("torch"):
        ...     kernel_source()
        "safe_pilco.settings.kernel('torch')"
    """
    block = _block.get()
    if block is not None:
        return f"safe_pilco.settings.kernel({block!r})"
    if _process is not None:
        return f"safe_pilco.settings.set_kernel({_process!r})"
    value = os.environ.get(ENV_KERNEL, "").strip().lower()
    if value:
        return f"{ENV_KERNEL}={value}"
    if kernel_from_environment() == "torch":
        return ENV_NO_FUSED
    return "the default"


def set_kernel(name: str | None) -> KernelName | None:
    """Set the process-wide value of :func:`kernel` (``None``: the environment's default again);
    returns the value it replaces (``None`` where none was set). ``with kernel(...)`` blocks
    still override it where they run.

    Example:
        >>> before = set_kernel("torch")
        >>> kernel(), kernel_source()
        ('torch', "safe_pilco.settings.set_kernel('torch')")
        >>> set_kernel(before)
        'torch'
    """
    global _process
    before = _process
    _process = None if name is None else _checked(name)
    return before


def use_fused() -> bool:
    """Whether an operation that the fused kernel applies to runs it: the dispatch point every
    such operation calls once, after checking that the kernel applies to its inputs.

    ``"torch"``: ``False`` (nothing is built or loaded). ``"auto"``: whether the kernel is
    available (built on the first call). ``"fused"``: ``True``, or
    :class:`~safe_pilco.errors.KernelUnavailable` with the reason it cannot be built or loaded.

    Example:
        >>> with kernel("torch"):  # nothing is built or loaded
        ...     use_fused()
        False
    """
    name = kernel()
    if name == "torch":
        return False
    from .moments import fused

    if fused.load_fused() is not None:
        return True
    if name == "fused":
        raise KernelUnavailable(
            f"kernel 'fused' was asked for, but the fused C++ kernel is unavailable "
            f"({fused.unavailable_reason()}); use kernel 'auto' or 'torch' for the pure-torch path"
        )
    return False
