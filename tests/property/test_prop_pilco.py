"""Properties of PILCO.propagate / expected_cost on tiny problems.

Any initial distribution (batched, singular, zero, at scales 1e-6..1e6) gives finite predicted
means and symmetric PSD covariances at every step and a saturating expected cost per step in
[0, 1], or raises NumericalError; an invalid initial distribution is a ValueError naming
initial_mean / initial_cov.
"""

from __future__ import annotations

import numpy as np
import torch
from _props import DT, assert_finite, assert_named_error, assert_psd, gaussians
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco import PILCO, LinearController, RBFController, SaturatingCost
from safe_pilco.errors import NumericalError
from safe_pilco.models import MGPR

_MODELS: dict[tuple[int, int], MGPR] = {}


def _model(D: int, seed: int) -> MGPR:
    if (D, seed) not in _MODELS:
        rng = np.random.default_rng(seed)
        X = rng.uniform(-2, 2, (6, D + 1))
        Y = 0.5 * np.tanh(X[:, :D] + X[:, D:]) + 0.02 * rng.standard_normal((6, D))
        _MODELS[(D, seed)] = MGPR(torch.as_tensor(X, dtype=DT), torch.as_tensor(Y, dtype=DT))
    return _MODELS[(D, seed)]


@given(
    draw=st.data(),
    D=st.integers(1, 2),
    model_seed=st.integers(0, 3),
    kind=st.sampled_from(["linear", "linear_sat", "rbf"]),
    horizon=st.integers(1, 3),
    gain=st.sampled_from([0.0, 1.0, 20.0]),
)
def test_propagation_is_a_valid_gaussian_with_costs_in_unit_interval(
    draw, D, model_seed, kind, horizon, gain
):
    case = draw.draw(gaussians(dim=D))
    gen = torch.Generator().manual_seed(model_seed)
    if kind == "rbf":
        ctrl = RBFController(D, 1, 3, 2.0, "sin", generator=gen)
    else:
        ctrl = LinearController(D, 1, 2.0 if kind == "linear_sat" else None, "sat", generator=gen)
    with torch.no_grad():
        for p in ctrl.parameters():
            p.mul_(gain)
    cost = SaturatingCost(torch.zeros(D, dtype=DT), torch.ones(D, dtype=DT))
    try:
        pilco = PILCO(_model(D, model_seed), ctrl, cost, horizon, case.mean, case.cov)
    except ValueError as exc:
        assert not case.valid, f"{case.description}: {exc!r}"
        assert_named_error(exc, ("initial_mean", "initial_cov"))
        return
    assert case.valid, f"{case.description}: invalid initial state accepted"
    try:
        with torch.no_grad():
            means, covs = pilco.propagate()
            step_costs = pilco.expected_cost(per_step=True)
    except NumericalError as exc:
        assert "PILCO" in str(exc)
        return
    batch = torch.broadcast_shapes(case.mean.shape[:-1], case.cov.shape[:-2])
    assert means.shape == (*batch, horizon + 1, D)
    assert covs.shape == (*batch, horizon + 1, D, D)
    assert_finite(means, covs, step_costs)
    torch.testing.assert_close(covs, covs.transpose(-1, -2), rtol=0, atol=0)
    # PSD relative to each covariance's own scale (steps 1.. are O(model variance))
    assert_psd(covs[..., 1:, :, :], rtol=1e-9, atol=0.0)
    assert bool(((step_costs >= 0) & (step_costs <= 1)).all()), step_costs
