"""Dynamics models: Gaussian-process regression with exact moment matching."""

from .mgpr import MGPR, FitResult

__all__ = ["MGPR", "FitResult"]
