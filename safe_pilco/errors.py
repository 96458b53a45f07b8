"""Exceptions raised by safe_pilco.

Bad user input raises the built-in :class:`ValueError` (or :class:`TypeError`) with a message that
names the argument; numerical failures that could not be repaired raise :class:`NumericalError`.
Errors of the library's own making derive from :class:`SafePilcoError`, so that a caller (the
``safe-pilco`` command among them) can tell them from bugs.
"""

from __future__ import annotations


class SafePilcoError(Exception):
    """Base class of the errors safe_pilco raises on purpose."""


class NumericalError(SafePilcoError, RuntimeError):
    """A computation produced NaN/inf or a matrix that could not be factorised, even after the
    documented repairs (jitter, symmetrisation) were tried."""


class RunDirectoryError(SafePilcoError, ValueError):
    """A run directory cannot be used as asked: owned by another process, holding another run,
    not a run directory, or with no usable checkpoint. The message names the directory."""
