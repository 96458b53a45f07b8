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

from ..models import MGPR
from ..pilco import PILCO
from ..policy.controllers import Controller
from ..policy.features import StateFeatures
from ..transforms import StateNormalizer
from .constraints import Constraint
from .risk import RiskEstimator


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
    r"""``(num_samples, T+1, D)`` state trajectories drawn from the model (see the module doc).

    :math:`x_0 \sim \mathcal N(m_0, S_0)` (``initial_mean: (D,)``, ``initial_cov: (D, D)``),
    then :math:`x_{t+1} = x_t + \mu(z_t) + \sigma(z_t) \circ \varepsilon_t`,
    :math:`\varepsilon_t \sim \mathcal N(0, I)`, for ``t < horizon``, with the GP's latent
    predictive mean and variance at :math:`z_t = [\phi(x_t), \pi(x_t)]`.

    Example:
        >>> from safe_pilco import MGPR, LinearController
        >>> from safe_pilco.policy.features import StateFeatures
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(20, 2, generator=gen, dtype=torch.float64) - 1
        >>> model = MGPR(xu, 0.5 * xu[:, 1:])
        >>> paths = sample_trajectories(
        ...     model, LinearController(1, 1), StateFeatures(1), torch.zeros(1, dtype=torch.float64),
        ...     0.01 * torch.eye(1, dtype=torch.float64), horizon=5, num_samples=100, generator=gen,
        ... )
        >>> tuple(paths.shape)
        (100, 6, 1)
    """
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

    Example:
        >>> result = CalibrationResult(torch.tensor([[0.1]]), torch.tensor([[0.12]]), torch.tensor([[0.01]]), 1000)
        >>> round(result.max_gap, 6)
        0.02
    """

    predicted: Tensor
    observed: Tensor
    standard_error: Tensor
    num_samples: int

    @property
    def max_gap(self) -> float:
        """``max |predicted - observed|`` over steps and constraints."""
        return float((self.predicted - self.observed).abs().max())

    @property
    def mean_gap(self) -> float:
        """``mean |predicted - observed|`` over steps and constraints."""
        return float((self.predicted - self.observed).abs().mean())

    def summary(self) -> str:
        """One line: the gaps and the largest predicted and observed probabilities."""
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
    """Compare predicted and sampled per-step violation probabilities for ``pilco``'s policy.

    The prediction is the :class:`~safe_pilco.safety.risk.RiskEstimator`'s ``per_step`` of one
    moment-matched propagation, ``(T, K)``; the observation is the frequency of ``g_k(x_t) > 0``
    in ``num_samples`` trajectories of :func:`sample_trajectories` (seeded by ``seed``).
    ``to_raw``: the normalisation of ``pilco``'s states, if the constraints are in raw units.

    Example:
        >>> from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
        >>> from safe_pilco.safety import HalfspaceConstraint
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(30, 2, generator=gen, dtype=torch.float64) - 1
        >>> model = MGPR(xu, 0.5 * xu[:, 1:])
        >>> one = torch.ones(1, dtype=torch.float64)
        >>> pilco = PILCO(model, LinearController(1, 1), SaturatingCost(0 * one, one), 3, 0 * one, 0.04 * torch.eye(1, dtype=torch.float64))
        >>> result = violation_calibration(pilco, [HalfspaceConstraint([1.0], 0.2)], 2000)
        >>> tuple(result.predicted.shape), result.max_gap < 0.1
        ((3, 1), True)
    """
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
