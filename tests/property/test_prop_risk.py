"""Properties of safe_pilco.safety.risk: aggregations are ordered (max <= independent <= union) and
monotone in every per-step probability; trajectory risks are probabilities."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _props import DT, assert_named_error, assert_probability, gaussians
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco.safety.constraints import BoxConstraint, EllipsoidObstacle, HalfspaceConstraint
from safe_pilco.safety.risk import RiskEstimator, aggregate

probabilities = st.sampled_from([0.0, 1e-300, 1e-12, 1e-3, 0.3, 0.999999, 1.0])


@st.composite
def probability_tables(draw):
    T, K = draw(st.integers(1, 5)), draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.0, 1.0, (T, K)) ** draw(st.sampled_from([1.0, 4.0, 30.0]))
    for _ in range(draw(st.integers(0, 3))):  # a few extreme entries
        p[rng.integers(0, T), rng.integers(0, K)] = draw(probabilities)
    return torch.as_tensor(p, dtype=DT)


@given(p=probability_tables(), seed=st.integers(0, 2**16), bump=st.floats(0.0, 1.0))
def test_aggregations_are_ordered_and_monotone(p, seed, bump):
    dims = (-2, -1)
    union = aggregate(p, "union", dims)
    independent = aggregate(p, "independent", dims)
    largest = aggregate(p, "max", dims)
    for value in (independent, largest):
        assert_probability(value)
    assert float(largest) <= float(independent) + 1e-12
    assert float(independent) <= float(union) + 1e-12
    # raise one entry: no aggregation may decrease
    rng = np.random.default_rng(seed)
    q = p.clone()
    i, j = rng.integers(0, p.shape[0]), rng.integers(0, p.shape[1])
    q[i, j] = q[i, j] + bump * (1.0 - q[i, j])
    for kind in ("union", "independent", "max"):
        assert float(aggregate(q, kind, dims)) >= float(aggregate(p, kind, dims)) - 1e-15, kind


def test_unknown_aggregation_is_named():
    with pytest.raises(ValueError, match="aggregation"):
        aggregate(torch.zeros(2, 2, dtype=DT), "mean", (-1,))  # type: ignore[arg-type]


@given(case=gaussians(dim=2), steps=st.integers(1, 3), seed=st.integers(0, 2**16))
def test_trajectory_risk_is_a_probability_for_every_aggregation(case, steps, seed):
    rng = np.random.default_rng(seed)
    constraints = [
        HalfspaceConstraint(
            rng.standard_normal(2) + np.array([1e-3, 0.0]), float(rng.standard_normal())
        ),
        BoxConstraint([-1.0, -1.0], [1.0, 1.0], [0, 1], safe_inside=bool(rng.integers(2))),
        EllipsoidObstacle.circle(rng.standard_normal(2).tolist(), 0.5, [0, 1]),
    ]
    means = case.mean[..., None, :].expand(*case.mean.shape[:-1], steps + 1, 2)
    covs = case.cov[..., None, :, :].expand(*case.cov.shape[:-2], steps + 1, 2, 2)
    batch = torch.broadcast_shapes(case.mean.shape[:-1], case.cov.shape[:-2])
    means, covs = means.expand(*batch, steps + 1, 2), covs.expand(*batch, steps + 1, 2, 2)
    totals = {}
    for kind in ("union", "independent", "max"):
        try:
            risk = RiskEstimator(constraints, kind).trajectory_risk(means, covs)
        except Exception as exc:  # the property is about which exceptions
            assert not case.valid, f"{case.description}: {exc!r}"
            assert_named_error(exc, ("mean", "cov"))
            return
        assert case.valid, f"{case.description}: invalid input accepted"
        assert risk.per_step.shape == (*batch, steps, 3)
        for value in (risk.per_step, risk.per_constraint, risk.total):
            assert_probability(value)
        assert bool(torch.isfinite(risk.penalty).all())
        totals[kind] = risk.total
    assert bool((totals["max"] <= totals["independent"] + 1e-12).all())
    assert bool((totals["independent"] <= totals["union"] + 1e-12).all())
