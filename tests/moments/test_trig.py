"""Sine/cosine features of Gaussian angles (gTrig) against Monte Carlo and closed forms."""

from __future__ import annotations

import math

import torch

from safe_pilco.moments.trig import trig_features, trig_moments

DT = torch.float64


def test_trig_moments_against_monte_carlo(mc, random_spd) -> None:
    gen = torch.Generator().manual_seed(0)
    mean = torch.tensor([0.3, -1.0, 2.5, 0.7], dtype=DT)
    cov = random_spd(4, gen, scale=0.5)
    angles = [1, 2]
    m_phi, s_phi, c_x_phi = trig_moments(mean, cov, angles)
    x = mc.sample(mean, cov, 400_000, gen)
    phi = trig_features(x, angles)
    mc.assert_mean(phi, m_phi)
    mc.assert_cov(phi, phi, s_phi)
    mc.assert_cov(x, phi, c_x_phi)
    # the state block of the moments is the input itself
    torch.testing.assert_close(m_phi[:4], mean)
    torch.testing.assert_close(s_phi[:4, :4], cov)


def test_single_angle_closed_form() -> None:
    m, v = torch.tensor([0.8], dtype=DT), torch.tensor([[0.3]], dtype=DT)
    m_phi, s_phi, _ = trig_moments(m, v, [0])
    damp = math.exp(-0.15)
    assert float(m_phi[1]) == pytest_approx(damp * math.sin(0.8))
    assert float(m_phi[2]) == pytest_approx(damp * math.cos(0.8))
    # Var[sin] + Var[cos] = 1 - |E[e^{iθ}]|² = 1 - e^{-v}
    assert float(s_phi[1, 1] + s_phi[2, 2]) == pytest_approx(1 - math.exp(-0.3))


def test_zero_variance_is_deterministic() -> None:
    m = torch.tensor([0.2, 1.1], dtype=DT)
    m_phi, s_phi, c = trig_moments(m, torch.zeros(2, 2, dtype=DT), [1])
    torch.testing.assert_close(m_phi, trig_features(m, [1]))
    assert float(s_phi.abs().max()) < 1e-15 and float(c.abs().max()) < 1e-15


def test_batched_equals_looped(random_spd) -> None:
    gen = torch.Generator().manual_seed(2)
    means = torch.randn(3, 3, generator=gen, dtype=DT)
    covs = torch.stack([random_spd(3, gen) for _ in range(3)])
    batched = trig_moments(means, covs, [0, 2])
    for i in range(3):
        single = trig_moments(means[i], covs[i], [0, 2])
        for b, s in zip(batched, single, strict=True):
            torch.testing.assert_close(b[i], s, rtol=1e-13, atol=1e-15)


def test_gradcheck() -> None:
    gen = torch.Generator().manual_seed(3)
    mean = torch.randn(3, generator=gen, dtype=DT, requires_grad=True)
    L = (0.5 * torch.randn(3, 3, generator=gen, dtype=DT)).requires_grad_()

    def f(mean, L):
        return trig_moments(mean, L @ L.T + 0.1 * torch.eye(3, dtype=DT), [0, 1])

    assert torch.autograd.gradcheck(f, (mean, L))


def pytest_approx(value: float):
    import pytest

    return pytest.approx(value, rel=1e-12, abs=1e-14)
