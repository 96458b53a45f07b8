"""Predicted violation probabilities against trajectories sampled from the same model."""

from __future__ import annotations

import pytest
import torch

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
from safe_pilco.safety.calibration import sample_trajectories, violation_calibration
from safe_pilco.safety.constraints import HalfspaceConstraint

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")


def linear_pilco() -> PILCO:
    """A GP of the linear system x' = 0.9 x + 0.3 u + noise (std 0.05), an unsquashed linear
    controller: here moment matching is nearly exact, so calibration must be tight."""
    gen = torch.Generator().manual_seed(0)
    x = 4 * torch.rand(150, 1, generator=gen, dtype=DT) - 2
    u = 2 * torch.rand(150, 1, generator=gen, dtype=DT) - 1
    y = -0.1 * x + 0.3 * u + 0.05 * torch.randn(150, 1, generator=gen, dtype=DT)
    model = MGPR(torch.cat([x, u], -1), y)
    model.fit(restarts=1, maxiter=100, seed=0)
    controller = LinearController(1, 1)
    with torch.no_grad():
        controller.weight.fill_(0.5)
        controller.bias.fill_(0.4)
    cost = SaturatingCost(torch.zeros(1, dtype=DT), torch.ones(1, dtype=DT))
    return PILCO(
        model, controller, cost, 6, torch.tensor([0.2], dtype=DT), 0.04 * torch.eye(1, dtype=DT)
    )


def test_sampled_trajectories_have_the_right_shape_and_start() -> None:
    pilco = linear_pilco()
    gen = torch.Generator().manual_seed(1)
    paths = sample_trajectories(
        pilco.model,
        pilco.controller,
        pilco.features,
        pilco.initial_mean,
        pilco.initial_cov,
        6,
        20000,
        generator=gen,
    )
    assert paths.shape == (20000, 7, 1)
    assert abs(float(paths[:, 0, 0].mean()) - 0.2) < 5 * 0.2 / 20000**0.5
    # The moment-matched means agree with the sampled means (near-linear dynamics).
    means, _ = pilco.propagate()
    se = paths.std(0) / 20000**0.5
    assert bool(((paths.mean(0) - means).abs() <= 5 * se + 0.01).all())


def test_predicted_violation_probabilities_are_calibrated() -> None:
    pilco = linear_pilco()
    result = violation_calibration(pilco, [HalfspaceConstraint([1.0], 0.5)], 20000, seed=3)
    assert result.predicted.shape == (6, 1)
    assert float(result.predicted.max()) > 0.05  # a non-trivial risk is being checked
    tolerance = 5 * result.standard_error + 0.02  # MC error + the Gaussian approximation
    assert bool(((result.predicted - result.observed).abs() <= tolerance).all()), result.summary()
