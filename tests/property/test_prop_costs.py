"""Properties of safe_pilco.policy.costs: expected saturating costs lie in [0, 1] with variance at most
E(1 - E); quadratic costs are non-negative; bad input is named."""

from __future__ import annotations

import numpy as np
import torch
from _props import DT, assert_finite, assert_named_error, gaussians
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco.policy.costs import CostSum, QuadraticCost, SaturatingCost


def _weights(rng: np.random.Generator, D: int, kind: str, scale: float) -> torch.Tensor:
    A = rng.standard_normal((D, D))
    W = {"full": A @ A.T / D + 0.1 * np.eye(D), "low_rank": A[:, :1] @ A[:, :1].T}.get(
        kind, np.diag(rng.uniform(0.0, 2.0, D))
    )
    return torch.as_tensor(scale * W, dtype=DT)


@given(
    case=gaussians(),
    seed=st.integers(0, 2**16),
    wkind=st.sampled_from(["full", "low_rank", "diag"]),
    wscale=st.sampled_from([1e-6, 1.0, 1e6]),
    variance=st.booleans(),
)
def test_saturating_and_quadratic_expectations(case, seed, wkind, wscale, variance):
    D = case.mean.shape[-1]
    rng = np.random.default_rng(seed)
    target = torch.as_tensor(rng.standard_normal(D), dtype=DT)
    W = _weights(rng, D, wkind, wscale)
    sat = SaturatingCost(target, W)
    quad = QuadraticCost(target, W)
    two = CostSum([sat, SaturatingCost(-target, W)], [0.3, 0.7])
    for cost in (sat, quad, two):
        try:
            out = cost.expected(case.mean, case.cov, return_variance=variance)
        except Exception as exc:  # the property is about which exceptions
            assert not case.valid, f"{case.description}: {exc!r}"
            assert_named_error(exc, ("mean", "cov"))
            return
        assert case.valid, f"{case.description}: invalid input accepted"
        e, v = out if variance else (out, None)
        if cost is quad:
            if bool(torch.isfinite(e).all()):  # 1e6 weights x 1e6 states overflow honestly
                assert bool((e >= -1e-12 * e.abs().max()).all())
            continue
        assert_finite(e)
        top = 1.0  # both saturating costs have weights summing to 1
        assert bool(((e >= -1e-12) & (e <= top + 1e-12)).all()), f"E[c] = {e}"
        if v is not None:
            assert_finite(v)
            # Var of a variable in [0, 1] with mean E is at most E (1 - E)
            assert bool((v >= 0).all()) and bool((v <= e * (1 - e) + 1e-10).all()), (e, v)
