"""State features in the propagation: sin/cos inputs for the controller and the GP."""

from __future__ import annotations

import pytest
import torch

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
from safe_pilco.policy.costs import FeatureCost, NormalizedCost
from safe_pilco.policy.features import StateFeatures
from safe_pilco.transforms import StateNormalizer

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")


def test_default_dims_drop_the_raw_angles() -> None:
    f = StateFeatures(3, (1,))
    assert f.feature_dim == 5
    assert f.policy_dims == (0, 2, 3, 4) and f.model_dims == (0, 2, 3, 4)
    assert StateFeatures(2).is_identity
    x = torch.tensor([0.5, 1.0, -2.0], dtype=DT)
    torch.testing.assert_close(
        f.policy_input(x),
        torch.tensor(
            [0.5, -2.0, torch.sin(torch.tensor(1.0)), torch.cos(torch.tensor(1.0))], dtype=DT
        ),
    )


def test_bad_dims_are_named() -> None:
    with pytest.raises(ValueError, match="angle_dims"):
        StateFeatures(2, (2,))
    with pytest.raises(ValueError, match="policy_dims"):
        StateFeatures(2, (1,), policy_dims=(7,))


def pendulum_like() -> tuple[PILCO, MGPR]:
    """A GP of a damped pendulum-like system on (θ̇, θ) with sin/cos inputs, a linear controller."""
    gen = torch.Generator().manual_seed(0)
    feats = StateFeatures(2, (1,))
    x = torch.stack(
        [
            2 * torch.rand(200, generator=gen, dtype=DT) - 1,
            4 * torch.rand(200, generator=gen, dtype=DT) - 2,
        ],
        -1,
    )
    u = 2 * torch.rand(200, 1, generator=gen, dtype=DT) - 1
    dtheta_dot = 0.1 * (u[:, 0] - torch.sin(x[:, 1])) - 0.05 * x[:, 0]
    dtheta = 0.1 * x[:, 0]
    y = torch.stack([dtheta_dot, dtheta], -1) + 0.002 * torch.randn(200, 2, generator=gen, dtype=DT)
    model = MGPR(feats.model_input(x, u), y)
    model.fit(restarts=1, maxiter=60, seed=0)
    controller = LinearController(3, 1, generator=gen)
    with torch.no_grad():
        controller.weight.copy_(torch.tensor([[0.3, -0.5, 0.2]], dtype=DT))
    cost = FeatureCost(
        SaturatingCost(
            torch.tensor([0.0, 0.0, 0.0, -1.0], dtype=DT),
            torch.tensor([0.0, 0.0, 4.0, 4.0], dtype=DT),
        ),
        feats,
    )
    pilco = PILCO(
        model,
        controller,
        cost,
        1,
        torch.tensor([0.2, 0.5], dtype=DT),
        0.05 * torch.eye(2, dtype=DT),
        features=feats,
    )
    return pilco, model


def test_one_step_with_trig_features_against_monte_carlo(mc) -> None:
    """Mean of x₁ is exact (E[Δ] under the trig-feature Gaussian match is the only approximation);
    covariance within MC error plus the linear-Gaussian link PILCO uses for Cov[θ, Δ]."""
    pilco, model = pendulum_like()
    means, covs = pilco.propagate()
    gen = torch.Generator().manual_seed(1)
    x0 = mc.sample(pilco.initial_mean, pilco.initial_cov, 200_000, gen)
    u = pilco.controller(pilco.features.policy_input(x0))
    m, v = model.predict(pilco.features.model_input(x0, u))
    x1 = x0 + m + v.sqrt() * torch.randn(m.shape, generator=gen, dtype=DT)
    se = x1.std(0) / 200_000**0.5
    assert bool(((x1.mean(0) - means[1]).abs() <= 5 * se + 2e-3).all()), (x1.mean(0), means[1])
    torch.testing.assert_close(covs[1], torch.cov(x1.T), rtol=0.05, atol=2e-4)


def test_normalized_cost_equals_raw_cost() -> None:
    norm = StateNormalizer(torch.tensor([1.0, -2.0], dtype=DT), torch.tensor([2.0, 0.5], dtype=DT))
    raw = SaturatingCost(torch.tensor([0.5, -1.0], dtype=DT), torch.tensor([1.0, 2.0], dtype=DT))
    cost = NormalizedCost(raw, norm)
    m = torch.tensor([0.3, 0.1], dtype=DT)
    S = torch.tensor([[0.2, 0.05], [0.05, 0.1]], dtype=DT)
    m_z, S_z = norm.normalize_gaussian(m, S)
    torch.testing.assert_close(cost.expected(m_z, S_z), raw.expected(m, S))
    torch.testing.assert_close(cost(norm.normalize(m)), raw(m))
    back = norm.to_raw_gaussian(m_z, S_z)
    torch.testing.assert_close(back[0], m)
    torch.testing.assert_close(back[1], S)


def test_normalizer_from_data_keeps_angles_unscaled() -> None:
    states = torch.tensor([[0.0, 1.0], [2.0, 3.0], [4.0, -1.0]], dtype=DT)
    norm = StateNormalizer.from_data(states, angle_dims=[1])
    assert norm.offset.tolist() == [2.0, 0.0] and norm.scale[1] == 1.0
    with pytest.raises(ValueError, match="scale"):
        StateNormalizer(torch.zeros(2, dtype=DT), torch.tensor([1.0, 0.0], dtype=DT))
