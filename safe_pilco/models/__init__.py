"""Dynamics models: Gaussian-process regression with exact moment matching."""

from .mgpr import MGPR, FitResult
from .sparse import SparseMGPR

__all__ = ["MGPR", "FitResult", "SparseMGPR"]
