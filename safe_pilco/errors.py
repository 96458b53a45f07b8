"""Exceptions raised by safe_pilco.

Bad user input raises the built-in :class:`ValueError` (or :class:`TypeError`) with a message that
names the argument; numerical failures that could not be repaired raise :class:`NumericalError`.
Errors of the library's own making derive from :class:`SafePilcoError`, so that a caller (the
``safe-pilco`` command among them) can tell them from bugs.
"""

from __future__ import annotations

from pathlib import Path


class SafePilcoError(Exception):
    """Base class of the errors safe_pilco raises on purpose.

    Example:
        >>> from safe_pilco.experiment.rules import ConfigError
        >>> from safe_pilco.sweep.spec import SweepError
        >>> [issubclass(e, SafePilcoError) for e in (NumericalError, RunDirectoryError,
        ...                                          FigureDataError, KernelUnavailable)]
        [True, True, True, True]
        >>> issubclass(ValueError, SafePilcoError)  # bad input is a plain ValueError, not ours
        False
    """


class NumericalError(SafePilcoError, RuntimeError):
    """A computation produced NaN/inf or a matrix that could not be factorised, even after the
    documented repairs (jitter, symmetrisation) were tried.

    Example:
        >>> try:
        ...     raise NumericalError("Cholesky failed after jitter 1e-06")
        ... except RuntimeError as error:  # also a RuntimeError
        ...     print(type(error).__name__, "-", error)
        NumericalError - Cholesky failed after jitter 1e-06
    """


class RunDirectoryError(SafePilcoError, ValueError):
    """A run directory cannot be used as asked: owned by another process, holding another run,
    not a run directory, or with no usable checkpoint. The message names the directory.

    Example:
        >>> import tempfile
        >>> from safe_pilco.experiment.loop import load_run
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     try:
        ...         load_run(folder)
        ...     except RunDirectoryError as error:
        ...         print(isinstance(error, ValueError), folder in str(error))
        True True
    """


class FigureDataError(SafePilcoError):
    """A figure's input is missing: names the run directory and the missing file or key.

    ``run_dir``: the run directory (``None`` where no run was found at all); ``missing``: the
    missing file relative to it, or ``FILE:KEY`` for a missing column or array.

    Example:
        >>> from pathlib import Path
        >>> error = FigureDataError("no metrics", run_dir=Path("runs/a"), missing="metrics.csv")
        >>> str(error), error.run_dir, error.missing
        ('no metrics', PosixPath('runs/a'), 'metrics.csv')
    """

    def __init__(self, message: str, *, run_dir: Path | None = None, missing: str = "") -> None:
        super().__init__(message)
        self.run_dir = run_dir
        self.missing = missing


class KernelUnavailable(SafePilcoError, RuntimeError):
    """The fused C++ kernel was required (:func:`safe_pilco.settings.kernel` ``"fused"``) but
    cannot be built or loaded here; the message gives the reason (no compiler, no ``ninja``, a
    failed build, ...). ``"auto"`` falls back to the pure-torch path instead.

    Example:
        >>> issubclass(KernelUnavailable, RuntimeError)
        True
        >>> from safe_pilco import settings
        >>> with settings.kernel("torch"):  # the torch path never needs the kernel
        ...     settings.use_fused()
        False
    """
