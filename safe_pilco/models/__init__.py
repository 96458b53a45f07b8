"""Dynamics models: Gaussian-process regression with exact moment matching, and its one-step view."""

from .mgpr import MGPR, FitResult
from .sparse import SparseMGPR
from .step_model import GPStepModel

__all__ = ["MGPR", "FitResult", "GPStepModel", "SparseMGPR"]
