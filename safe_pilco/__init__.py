"""safe_pilco: PILCO and Safe-PILCO — data-efficient, safe model-based RL in PyTorch."""

from .errors import NumericalError
from .models import MGPR, FitResult
from .pilco import PILCO, PolicyResult, propagate_step
from .policy.controllers import Controller, LinearController, RBFController
from .policy.costs import Cost, CostSum, QuadraticCost, SaturatingCost
from .safety import (
    GPMPC,
    BoxConstraint,
    Constraint,
    EllipsoidObstacle,
    FilteredPolicy,
    HalfspaceConstraint,
    RiskEstimator,
    SafePILCO,
    SafetyFilter,
)

__version__ = "0.1.0"

__all__ = [
    "GPMPC",
    "MGPR",
    "PILCO",
    "BoxConstraint",
    "Constraint",
    "Controller",
    "Cost",
    "CostSum",
    "EllipsoidObstacle",
    "FilteredPolicy",
    "FitResult",
    "HalfspaceConstraint",
    "LinearController",
    "NumericalError",
    "PolicyResult",
    "QuadraticCost",
    "RBFController",
    "RiskEstimator",
    "SafePILCO",
    "SafetyFilter",
    "SaturatingCost",
    "__version__",
    "propagate_step",
]
