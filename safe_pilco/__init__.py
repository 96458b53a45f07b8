"""safe_pilco: PILCO and Safe-PILCO — data-efficient, safe model-based RL in PyTorch."""

from .constraints import BoxConstraint, Constraint, EllipsoidObstacle, HalfspaceConstraint
from .controllers import Controller, LinearController, RBFController
from .costs import Cost, CostSum, QuadraticCost, SaturatingCost
from .errors import NumericalError
from .models import MGPR, FitResult
from .pilco import PILCO, PolicyResult, propagate_step

__version__ = "0.1.0"

__all__ = [
    "MGPR",
    "PILCO",
    "BoxConstraint",
    "Constraint",
    "Controller",
    "Cost",
    "CostSum",
    "EllipsoidObstacle",
    "FitResult",
    "HalfspaceConstraint",
    "LinearController",
    "NumericalError",
    "PolicyResult",
    "QuadraticCost",
    "RBFController",
    "SaturatingCost",
    "__version__",
    "propagate_step",
]
