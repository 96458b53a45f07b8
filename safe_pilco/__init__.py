"""safe_pilco: PILCO and Safe-PILCO — data-efficient, safe model-based RL in PyTorch.

Every class a user constructs is importable from here; the layout of the package is described
in ``docs/architecture.md``.
"""

from .errors import FigureDataError, NumericalError, RunDirectoryError, SafePilcoError
from .experiment.config import ConfigError, load_experiment
from .experiment.loop import LearningLoop, load_run, resume_experiment, run_experiment
from .experiment.run_directory import RunDirectory
from .models import MGPR, FitResult, GPStepModel, SparseMGPR
from .pilco import PILCO, PolicyResult, propagate_step
from .policy.controllers import Controller, LinearController, RBFController
from .policy.costs import Cost, CostSum, FeatureCost, NormalizedCost, QuadraticCost, SaturatingCost
from .policy.features import StateFeatures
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
from .transforms import StateNormalizer

__version__ = "0.1.0"

__all__ = [
    "GPMPC",
    "MGPR",
    "PILCO",
    "BoxConstraint",
    "ConfigError",
    "Constraint",
    "Controller",
    "Cost",
    "CostSum",
    "EllipsoidObstacle",
    "FeatureCost",
    "FigureDataError",
    "FilteredPolicy",
    "FitResult",
    "GPStepModel",
    "HalfspaceConstraint",
    "LearningLoop",
    "LinearController",
    "NormalizedCost",
    "NumericalError",
    "PolicyResult",
    "QuadraticCost",
    "RBFController",
    "RiskEstimator",
    "RunDirectory",
    "RunDirectoryError",
    "SafePILCO",
    "SafePilcoError",
    "SafetyFilter",
    "SaturatingCost",
    "SparseMGPR",
    "StateFeatures",
    "StateNormalizer",
    "__version__",
    "load_experiment",
    "load_run",
    "propagate_step",
    "resume_experiment",
    "run_experiment",
]
