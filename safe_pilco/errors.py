"""Exceptions raised by safe_pilco.

Bad user input raises the built-in :class:`ValueError` (or :class:`TypeError`) with a message that
names the argument; numerical failures that could not be repaired raise :class:`NumericalError`.
Errors of the library's own making derive from :class:`SafePilcoError`, so that a caller (the
``safe-pilco`` command among them) can tell them from bugs.
"""

from __future__ import annotations

from pathlib import Path


class SafePilcoError(Exception):
    """Base class of the errors safe_pilco raises on purpose."""


class NumericalError(SafePilcoError, RuntimeError):
    """A computation produced NaN/inf or a matrix that could not be factorised, even after the
    documented repairs (jitter, symmetrisation) were tried."""


class RunDirectoryError(SafePilcoError, ValueError):
    """A run directory cannot be used as asked: owned by another process, holding another run,
    not a run directory, or with no usable checkpoint. The message names the directory."""


class FigureDataError(SafePilcoError):
    """A figure's input is missing: names the run directory and the missing file or key.

    ``run_dir``: the run directory (``None`` where no run was found at all); ``missing``: the
    missing file relative to it, or ``FILE:KEY`` for a missing column or array.
    """

    def __init__(self, message: str, *, run_dir: Path | None = None, missing: str = "") -> None:
        super().__init__(message)
        self.run_dir = run_dir
        self.missing = missing


class KernelUnavailable(SafePilcoError, RuntimeError):
    """The fused C++ kernel was required (:func:`safe_pilco.settings.kernel` ``"fused"``) but
    cannot be built or loaded here; the message gives the reason (no compiler, no ``ninja``, a
    failed build, ...). ``"auto"`` falls back to the pure-torch path instead."""
