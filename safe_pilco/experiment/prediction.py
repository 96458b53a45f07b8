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

    Example:
        >>> import torch
        >>> T, D = 2, 1
        >>> p = Prediction(torch.zeros(T + 1, D), torch.ones(T + 1, D, D), cost_mean=torch.tensor([0.5, 0.25]),
        ...                cost_var=torch.tensor([0.09, 0.16]), risk=None)
        >>> p.cost, round(p.cost_std_bound, 6)  # 0.5 + 0.25; 0.3 + 0.4 (float32)
        (0.75, 0.7)
        >>> sorted(p.arrays())  # no predicted_violation_prob without a risk
        ['predicted_cost_mean', 'predicted_cost_var', 'predicted_covs', 'predicted_means']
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
    gradients); the state distributions are returned in raw units.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.pilco import PILCO
        >>> from safe_pilco.policy.controllers import LinearController
        >>> from safe_pilco.policy.costs import SaturatingCost
        >>> from safe_pilco.transforms import StateNormalizer
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # normalised state and action
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]), lengthscales=[[1.0, 1.0]], signal_variance=0.1)
        >>> cost = SaturatingCost(torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
        >>> m0, S0 = torch.tensor([0.5], dtype=torch.float64), 0.01 * torch.eye(1, dtype=torch.float64)
        >>> pilco = PILCO(gp, LinearController(1, 1, weight=[[-0.5]]), cost, 3, m0, S0)
        >>> with settings.kernel("torch"):
        ...     p = predict(pilco, None, StateNormalizer([0.0], [2.0]))  # raw x = 2 z
        ...     means, covs = pilco.propagate()
        >>> p.means.shape, p.cost_mean.shape, p.risk  # (T+1, D), (T,), no constraints
        (torch.Size([4, 1]), torch.Size([3]), None)
        >>> bool(torch.allclose(p.means, 2 * means)), bool(torch.allclose(p.covs, 4 * covs))
        (True, True)
    """
    with torch.no_grad():
        means, covs = pilco.propagate()
        cost_mean, cost_var = pilco.cost.moments(means[1:], covs[1:], True)
        raw_means, raw_covs = normalizer.to_raw_gaussian(means, covs)
        risk = estimator.trajectory_risk(means, covs) if estimator is not None else None
    return Prediction(raw_means, raw_covs, cost_mean, cost_var, risk)
