"""Exceptions raised by safe_pilco.

Bad user input raises the built-in :class:`ValueError` (or :class:`TypeError`) with a message that
names the argument; numerical failures that could not be repaired raise :class:`NumericalError`.
"""

from __future__ import annotations


class NumericalError(RuntimeError):
    """A computation produced NaN/inf or a matrix that could not be factorised, even after the
    documented repairs (jitter, symmetrisation) were tried."""
