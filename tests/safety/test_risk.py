"""Risk estimator: per-step probabilities from one propagated trajectory and their aggregation."""

from __future__ import annotations

import math

import pytest
import torch

from safe_pilco.safety.constraints import BoxConstraint, HalfspaceConstraint
from safe_pilco.safety.risk import RiskEstimator, aggregate
from safe_pilco.transforms import StateNormalizer

DT = torch.float64


def trajectory(T: int = 5, D: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    means = torch.randn(T + 1, D, generator=gen, dtype=DT)
    A = torch.randn(T + 1, D, D, generator=gen, dtype=DT)
    covs = 0.3 * A @ A.transpose(-1, -2) + 0.05 * torch.eye(D, dtype=DT)
    return means, covs


def test_aggregations_on_known_values() -> None:
    p = torch.tensor([[0.1, 0.2], [0.0, 0.3]], dtype=DT)
    assert float(aggregate(p, "union", (-2, -1))) == pytest.approx(0.6)
    assert float(aggregate(p, "independent", (-2, -1))) == pytest.approx(1 - 0.9 * 0.8 * 1.0 * 0.7)
    assert float(aggregate(p, "max", (-2, -1))) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="aggregation"):
        aggregate(p, "mean", (-1,))  # type: ignore[arg-type]


def test_orderings_hold_max_le_independent_le_union() -> None:
    gen = torch.Generator().manual_seed(1)
    p = torch.rand(50, 6, 3, generator=gen, dtype=DT) * 0.2
    m = aggregate(p, "max", (-2, -1))
    ind = aggregate(p, "independent", (-2, -1))
    union = aggregate(p, "union", (-2, -1))
    assert bool((m <= ind + 1e-15).all()) and bool((ind <= union + 1e-15).all())


def test_per_step_matches_each_constraint_and_skips_the_initial_state() -> None:
    means, covs = trajectory()
    constraints = [HalfspaceConstraint([1.0, 0.0], 0.5), BoxConstraint([-1.0], [1.0], [1])]
    risk = RiskEstimator(constraints).trajectory_risk(means, covs)
    assert risk.per_step.shape == (5, 2)
    for t in range(1, 6):
        for k, c in enumerate(constraints):
            expected = c.violation_probability(means[t], covs[t])
            assert float(risk.per_step[t - 1, k]) == pytest.approx(float(expected), abs=1e-12)
    union = float(risk.per_step.sum())
    assert float(risk.penalty) == pytest.approx(union)
    assert float(risk.total) == pytest.approx(min(1.0, union))
    assert risk.per_constraint.shape == (2,)


def test_batched_trajectories_equal_looped() -> None:
    m1, c1 = trajectory()
    m2, c2 = m1 + 0.3, c1 * 1.5
    est = RiskEstimator([HalfspaceConstraint([0.5, -1.0], 0.2)], "independent")
    batched = est.trajectory_risk(torch.stack([m1, m2]), torch.stack([c1, c2]))
    for i, (m, c) in enumerate([(m1, c1), (m2, c2)]):
        single = est.trajectory_risk(m, c)
        torch.testing.assert_close(batched.per_step[i], single.per_step, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(batched.total[i], single.total, rtol=1e-12, atol=1e-14)


def test_normalizer_maps_back_to_raw_units() -> None:
    means, covs = trajectory()
    norm = StateNormalizer(torch.tensor([1.0, -2.0], dtype=DT), torch.tensor([2.0, 0.5], dtype=DT))
    constraint = HalfspaceConstraint([1.0, 1.0], 0.0)
    z_means, z_covs = norm.normalize_gaussian(means, covs)
    raw = RiskEstimator([constraint]).trajectory_risk(means, covs)
    via_z = RiskEstimator([constraint], normalizer=norm).trajectory_risk(z_means, z_covs)
    torch.testing.assert_close(via_z.per_step, raw.per_step, rtol=1e-10, atol=1e-14)


def test_risk_is_differentiable_in_the_trajectory() -> None:
    means, covs = trajectory(T=3)
    means.requires_grad_(True)
    est = RiskEstimator([HalfspaceConstraint([1.0, 0.0], 0.5)])
    est.trajectory_risk(means, covs).penalty.backward()
    assert means.grad is not None and bool(torch.isfinite(means.grad).all())
    assert float(means.grad[0].abs().sum()) == 0.0  # the initial state is not charged
    assert float(means.grad[1:, 0].min()) > 0.0  # moving towards the unsafe side raises the risk


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="constraints"):
        RiskEstimator([])
    with pytest.raises(ValueError, match="aggregation"):
        RiskEstimator([HalfspaceConstraint([1.0], 0.0)], "sum")  # type: ignore[arg-type]
    est = RiskEstimator([HalfspaceConstraint([1.0], 0.0)])
    with pytest.raises(ValueError, match="means"):
        est.trajectory_risk(torch.zeros(3, 1, dtype=DT), torch.zeros(4, 1, 1, dtype=DT))
    assert math.isfinite(
        float(
            est.trajectory_risk(torch.zeros(3, 1, dtype=DT), torch.zeros(3, 1, 1, dtype=DT)).total
        )
    )
