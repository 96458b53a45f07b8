"""The moment-matched prediction of a policy's trajectory, as a learned episode records it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..pilco import PILCO
from ..safety.risk import RiskEstimator, TrajectoryRisk
from ..transforms import StateNormalizer


@dataclass
class Prediction:
    """The moment-matched prediction of a policy's trajectory, in raw state units.

    Attributes:
        means: ``(T + 1, D)`` predicted state means (step 0: the initial state).
        covs: ``(T + 1, D, D)`` predicted state covariances.
        cost_mean, cost_var: ``(T,)`` expected cost and its variance per step ``t = 1..T``.
        risk: the constraint-violation risk (``None`` without constraints).
    """

    means: Tensor
    covs: Tensor
    cost_mean: Tensor
    cost_var: Tensor
    risk: TrajectoryRisk | None

    @property
    def cost(self) -> float:
        """The expected cost of the trajectory, ``Σ_t E[c(x_t)]``."""
        return float(self.cost_mean.sum())

    @property
    def cost_std_bound(self) -> float:
        """``Σ_t sd[c(x_t)]``, an upper bound on the standard deviation of the total cost."""
        return float(self.cost_var.clamp_min(0).sqrt().sum())

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays saved in a learned episode's file."""
        out = {
            "predicted_means": self.means.numpy(),
            "predicted_covs": self.covs.numpy(),
            "predicted_cost_mean": self.cost_mean.numpy(),
            "predicted_cost_var": self.cost_var.numpy(),
        }
        if self.risk is not None:
            out["predicted_violation_prob"] = self.risk.per_step.numpy()
        return out


def predict(
    pilco: PILCO, estimator: RiskEstimator | None, normalizer: StateNormalizer
) -> Prediction:
    """Propagate ``pilco``'s current policy and evaluate its cost moments and risk (no
    gradients); the state distributions are returned in raw units."""
    with torch.no_grad():
        means, covs = pilco.propagate()
        cost_mean, cost_var = pilco.cost.moments(means[1:], covs[1:], True)
        raw_means, raw_covs = normalizer.to_raw_gaussian(means, covs)
        risk = estimator.trajectory_risk(means, covs) if estimator is not None else None
    return Prediction(raw_means, raw_covs, cost_mean, cost_var, risk)
