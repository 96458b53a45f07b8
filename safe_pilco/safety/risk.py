"""Risk of a predicted trajectory: constraint-violation probabilities and their aggregation.

Every probability here is a probability of violation, ``P(g(x) > 0)`` (the sign convention of
:mod:`safe_pilco.safety.constraints`: ``g(x) <= 0`` is safe). The per-step probabilities
``p_tk = P(g_k(x_t) > 0)`` are computed from the moment-matched ``N(m_t, S_t)`` of **one**
propagation (all steps at once), never by re-propagating per step.

Aggregations of ``p_tk`` over the steps ``t = 1..T`` and the constraints ``k``:

* ``"union"`` (default): Boole's bound ``min(1, Σ_tk p_tk)`` — an upper bound on the probability of
  any violation along the trajectory whatever the dependence between steps (conservative);
* ``"independent"``: ``1 - Π_tk (1 - p_tk)`` (the original Safe-PILCO code's rule) — exact if the
  violation events are independent; an upper bound when the safe events are positively
  associated (``P(all safe) >= Π P(safe)``, typical of consecutive states of one trajectory), but
  not in general; never larger than ``"union"``;
* ``"max"``: ``max_tk p_tk`` — a lower bound on the probability of any violation (optimistic).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from ..transforms import StateNormalizer
from .constraints import Constraint

Aggregation = Literal["union", "independent", "max"]


def aggregate(probabilities: Tensor, aggregation: Aggregation, dims: tuple[int, ...]) -> Tensor:
    r"""Combine violation probabilities ``p`` over ``dims`` (see the module doc for the rules).

    ``"union"``: :math:`\sum p`; ``"independent"``: :math:`1 - \prod (1 - p)`; ``"max"``:
    :math:`\max p`. ``probabilities: (..., T, K)`` (any shape); the result drops ``dims``.
    ``"union"`` is returned unclamped here (a sum, which may exceed 1): use it as a penalty;
    :meth:`RiskEstimator.trajectory_risk` clamps the reported value to ``[0, 1]``.

    Example:
        >>> p = torch.tensor([[0.1, 0.2], [0.3, 0.0]], dtype=torch.float64)  # (T=2, K=2)
        >>> [round(float(aggregate(p, rule, (-2, -1))), 4) for rule in ("union", "independent", "max")]
        [0.6, 0.496, 0.3]
    """
    if aggregation == "union":
        return probabilities.sum(dim=dims)
    if aggregation == "independent":
        return 1.0 - torch.exp(torch.log1p(-probabilities.clamp(max=1.0 - 1e-16)).sum(dim=dims))
    if aggregation == "max":
        return probabilities.amax(dim=dims)
    raise ValueError(f"aggregation: expected 'union', 'independent' or 'max', got {aggregation!r}")


@dataclass
class TrajectoryRisk:
    """Risk of one (batch of) predicted trajectories.

    Attributes:
        per_step: ``(..., T, K)`` ``P(g_k(x_t) > 0)`` for ``t = 1..T``.
        per_constraint: ``(..., K)`` each constraint aggregated over time.
        total: ``(...)`` aggregated over time and constraints, in ``[0, 1]``.
        penalty: ``(...)`` the same aggregation without clamping (differentiable everywhere;
            what a penalised objective uses).

    Example:
        >>> from safe_pilco.safety import HalfspaceConstraint, RiskEstimator
        >>> risk = RiskEstimator([HalfspaceConstraint([1.0], 0.0)]).trajectory_risk(
        ...     torch.zeros(3, 1, dtype=torch.float64), torch.ones(3, 1, 1, dtype=torch.float64)
        ... )
        >>> tuple(risk.per_step.shape), risk.per_constraint.tolist(), float(risk.total)
        ((2, 1), [1.0], 1.0)
    """

    per_step: Tensor
    per_constraint: Tensor
    total: Tensor
    penalty: Tensor


class RiskEstimator:
    """Violation probabilities of the states predicted by PILCO.

    Args:
        constraints: the ``K`` constraints, in raw state units.
        aggregation: how to combine over time and constraints (default ``"union"``).
        normalizer: if the propagation runs on normalised states ``z``, the map back to raw
            units (exact: affine); ``None`` when predictions are already in raw units.

    Example:
        >>> from safe_pilco.safety import BoxConstraint
        >>> estimator = RiskEstimator([BoxConstraint(-1.0, 1.0, dims=[0])])  # safe: |x_0| <= 1
        >>> means = torch.zeros(4, 2, dtype=torch.float64)  # T + 1 = 4 states, D = 2
        >>> covs = 0.25 * torch.eye(2, dtype=torch.float64).expand(4, 2, 2)
        >>> [round(p, 4) for p in estimator.step_probabilities(means, covs)[:, 0].tolist()]  # P(|x_0| > 2 sd)
        [0.0455, 0.0455, 0.0455, 0.0455]
        >>> round(float(estimator.trajectory_risk(means, covs).total), 4)  # 3 steps, union bound
        0.1365
    """

    def __init__(
        self,
        constraints: Sequence[Constraint],
        aggregation: Aggregation = "union",
        *,
        normalizer: StateNormalizer | None = None,
    ) -> None:
        if not constraints:
            raise ValueError("constraints: expected at least one constraint")
        if aggregation not in ("union", "independent", "max"):
            raise ValueError(
                f"aggregation: expected 'union', 'independent' or 'max', got {aggregation!r}"
            )
        self.constraints = list(constraints)
        self.aggregation: Aggregation = aggregation
        self.normalizer = normalizer

    def step_probabilities(self, means: Tensor, covs: Tensor) -> Tensor:
        """``(..., K)`` violation probabilities of each state ``N(means, covs)``: ``(..., D)``."""
        if self.normalizer is not None:
            means, covs = self.normalizer.to_raw_gaussian(means, covs)
        return torch.stack([c.violation_probability(means, covs) for c in self.constraints], dim=-1)

    def trajectory_risk(self, means: Tensor, covs: Tensor) -> TrajectoryRisk:
        """Risk of a trajectory ``means: (..., T+1, D)``, ``covs: (..., T+1, D, D)``.

        Index 0 (the initial distribution, which no policy can change) is not charged.
        """
        if means.dim() < 2 or covs.shape[:-1] != means.shape:
            raise ValueError(
                f"means {tuple(means.shape)}, covs {tuple(covs.shape)}: expected (..., T+1, D) "
                "and (..., T+1, D, D)"
            )
        per_step = self.step_probabilities(means[..., 1:, :], covs[..., 1:, :, :])
        per_constraint = aggregate(per_step, self.aggregation, (-2,)).clamp(0.0, 1.0)
        penalty = aggregate(per_step, self.aggregation, (-2, -1))
        return TrajectoryRisk(per_step, per_constraint, penalty.clamp(0.0, 1.0), penalty)
