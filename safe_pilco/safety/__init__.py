r"""Safety: state constraints, their violation risk, Safe-PILCO, and run-time safety layers.

A constraint is ``g(x) <= 0`` on the safe side (:mod:`~safe_pilco.safety.constraints`, where the
convention is stated); every probability in this package is a probability of violation.

Modules, from the numerics up:

* :mod:`~safe_pilco.safety.probability` -- Gaussian probabilities (bivariate normal CDF, boxes,
  quadratic forms): pure, differentiable functions.
* :mod:`~safe_pilco.safety.constraints` -- :class:`HalfspaceConstraint`, :class:`BoxConstraint`,
  :class:`EllipsoidObstacle` and their violation probabilities under a Gaussian state.
* :mod:`~safe_pilco.safety.risk` -- :class:`RiskEstimator`: the risk of a predicted trajectory.
* :mod:`~safe_pilco.safety.safe_pilco` -- :class:`SafePILCO`: penalised policy search that rejects
  policies whose predicted risk is too high.
* :mod:`~safe_pilco.safety.calibration` -- predicted risks against trajectories sampled from the
  model.
* :mod:`~safe_pilco.safety.sampling` -- :class:`SampledVerifier`: whole trajectories drawn from
  the GP posterior (pathwise conditioning) and the Clopper–Pearson bound on their violation
  rate, Safe-PILCO's optional second test before a policy runs.
* :mod:`~safe_pilco.safety.monitor` -- :class:`TubeMonitor`, :class:`MonitoredPolicy`: the
  realised state against the predicted Gaussian at every step of an episode, and the hand-over
  when it leaves that tube.
* :mod:`~safe_pilco.safety.halfspaces` -- constraints as half-spaces near a point, and
  :mod:`~safe_pilco.safety.qp` -- the QP solved in place by OSQP: the pieces of the two run-time
  layers,
* :mod:`~safe_pilco.safety.filter` -- :class:`SafetyFilter`: the smallest change of an action
  that keeps the GP's prediction safe, and
* :mod:`~safe_pilco.safety.mpc` -- :class:`GPMPC`: chance-constrained model-predictive control.
"""

from .calibration import CalibrationResult, sample_trajectories, violation_calibration
from .constraints import BoxConstraint, Constraint, EllipsoidObstacle, HalfspaceConstraint
from .filter import STATUSES, FilteredPolicy, FilterResult, SafetyFilter, filter_from_config
from .halfspaces import linearize_constraint, num_halfspaces
from .monitor import LinearBackup, MonitoredPolicy, TubeMonitor
from .mpc import GPMPC, MPCResult, mpc_from_config
from .probability import bivariate_normal_cdf, mvn_rectangle_probability, quadratic_form_cdf
from .risk import Aggregation, RiskEstimator, TrajectoryRisk, aggregate
from .safe_pilco import SafeDecision, SafePILCO
from .sampling import SampledRisk, SampledVerifier

__all__ = [
    "GPMPC",
    "STATUSES",
    "Aggregation",
    "BoxConstraint",
    "CalibrationResult",
    "Constraint",
    "EllipsoidObstacle",
    "FilterResult",
    "FilteredPolicy",
    "HalfspaceConstraint",
    "LinearBackup",
    "MPCResult",
    "MonitoredPolicy",
    "RiskEstimator",
    "SafeDecision",
    "SafePILCO",
    "SafetyFilter",
    "SampledRisk",
    "SampledVerifier",
    "TrajectoryRisk",
    "TubeMonitor",
    "aggregate",
    "bivariate_normal_cdf",
    "filter_from_config",
    "linearize_constraint",
    "mpc_from_config",
    "mvn_rectangle_probability",
    "num_halfspaces",
    "quadratic_form_cdf",
    "sample_trajectories",
    "violation_calibration",
]
