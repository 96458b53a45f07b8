"""Calibration of the predicted violation probabilities against trajectories sampled from the model.

The moment-matched prediction replaces the state distribution at every step by a Gaussian. To
see what that costs, :func:`sample_trajectories` draws trajectories from the learned model
itself: ``x_0 ~ N(m_0, S_0)``, then ``x_{t+1} = x_t + Δ`` with ``Δ ~ N(μ(z_t), diag σ²(z_t))``, the
GP's predictive distribution at the sampled input ``z_t = [φ(x_t), π(x_t)]`` (independent across
steps and samples: the same conditional law the moment matching propagates, without the
Gaussian approximation of the state distribution). :func:`violation_calibration` compares the
predicted per-step probabilities with the observed frequencies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .constraints import Constraint
from .controllers import Controller
from .features import StateFeatures
from .models import MGPR
from .pilco import PILCO
from .risk import RiskEstimator
from .transforms import StateNormalizer


def sample_trajectories(
    model: MGPR,
    controller: Controller,
    features: StateFeatures,
    initial_mean: Tensor,
    initial_cov: Tensor,
    horizon: int,
    num_samples: int,
    *,
    generator: torch.Generator | None = None,
) -> Tensor:
    """``(num_samples, T+1, D)`` state trajectories drawn from the model (see the module doc)."""
    D = features.state_dim
    eigval, eigvec = torch.linalg.eigh(initial_cov)
    root = eigvec * eigval.clamp_min(0.0).sqrt()
    z0 = torch.randn(num_samples, D, generator=generator, dtype=initial_mean.dtype)
    x = initial_mean + z0 @ root.T
    states = [x]
    with torch.no_grad():
        for _ in range(horizon):
            u = controller(features.policy_input(x))
            mean, var = model.predict(features.model_input(x, u))
            noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
            x = x + mean + var.sqrt() * noise
            states.append(x)
    return torch.stack(states, dim=1)


@dataclass
class CalibrationResult:
    """Predicted ``(T, K)`` per-step violation probabilities, observed frequencies, and the gap.

    ``standard_error`` is the Monte-Carlo standard error of each frequency,
    ``sqrt(p (1 - p) / N)`` evaluated at the predicted ``p``.
    """

    predicted: Tensor
    observed: Tensor
    standard_error: Tensor
    num_samples: int

    @property
    def max_gap(self) -> float:
        return float((self.predicted - self.observed).abs().max())

    @property
    def mean_gap(self) -> float:
        return float((self.predicted - self.observed).abs().mean())

    def summary(self) -> str:
        return (
            f"per-step violation probability, predicted vs frequency in {self.num_samples} "
            f"sampled trajectories: max |gap| {self.max_gap:.4f}, mean |gap| {self.mean_gap:.4f}, "
            f"max predicted {float(self.predicted.max()):.4f}, max observed "
            f"{float(self.observed.max()):.4f}"
        )


def violation_calibration(
    pilco: PILCO,
    constraints: list[Constraint],
    num_samples: int = 10_000,
    *,
    to_raw: StateNormalizer | None = None,
    seed: int = 0,
) -> CalibrationResult:
    """Compare predicted and sampled per-step violation probabilities for ``pilco``'s policy."""
    estimator = RiskEstimator(constraints, normalizer=to_raw)
    with torch.no_grad():
        means, covs = pilco.propagate()
        predicted = estimator.trajectory_risk(means, covs).per_step  # (T, K)
    gen = torch.Generator().manual_seed(seed)
    paths = sample_trajectories(
        pilco.model,
        pilco.controller,
        pilco.features,
        pilco.initial_mean,
        pilco.initial_cov,
        pilco.horizon,
        num_samples,
        generator=gen,
    )
    raw = paths if to_raw is None else to_raw.to_raw(paths)
    observed = torch.stack(
        [(c.value(raw[:, 1:, :]) > 0).to(raw.dtype).mean(0) for c in constraints], dim=-1
    )
    se = (predicted * (1 - predicted) / num_samples).clamp_min(0).sqrt()
    if not math.isfinite(float(observed.sum())):
        raise RuntimeError("sampled trajectories became non-finite")
    return CalibrationResult(predicted, observed, se, num_samples)
