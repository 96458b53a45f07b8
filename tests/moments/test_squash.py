"""Tests of safe_pilco.moments.squash: exact moments of sine-squashed Gaussian actions."""

from __future__ import annotations

import math

import pytest
import torch

from safe_pilco.moments.squash import squash, squash_moments

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")
N_MC = 400_000


def _derivative(u, amplitude, kind):
    if kind == "sin":
        return amplitude * torch.cos(u)
    return amplitude * (9.0 * torch.cos(u) + 3.0 * torch.cos(3.0 * u)) / 8.0


def test_squash_pointwise_values_and_bounds():
    u = torch.linspace(-10.0, 10.0, 2001, dtype=DT)[:, None].expand(-1, 2)
    e = torch.tensor([0.5, 3.0], dtype=DT)
    g_sin = squash(u, e, "sin")
    g_sat = squash(u, e, "sat")
    torch.testing.assert_close(g_sin, e * torch.sin(u), rtol=0, atol=0)
    torch.testing.assert_close(g_sat, e * (9 * torch.sin(u) + torch.sin(3 * u)) / 8, rtol=0, atol=0)
    for g in (g_sin, g_sat):
        assert bool((g.abs() <= e * (1 + 1e-15)).all())
    # The saturation reaches its bound +-e at u = pi/2 and is flat there (g'(pi/2) = 0).
    half_pi = torch.full((1, 2), math.pi / 2, dtype=DT)
    torch.testing.assert_close(squash(half_pi, e, "sat")[0], e, rtol=1e-15, atol=0)
    torch.testing.assert_close(
        _derivative(half_pi, e, "sat")[0], torch.zeros(2, dtype=DT), rtol=0, atol=1e-14
    )


def test_unknown_kind_raises():
    u = torch.zeros(2, dtype=DT)
    with pytest.raises(ValueError, match="kind"):
        squash(u, torch.ones(2, dtype=DT), "tanh")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind"):
        eye, ones = torch.eye(2, dtype=DT), torch.ones(2, dtype=DT)
        squash_moments(u, eye, ones, "tanh")  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["sin", "sat"])
def test_squash_moments_monte_carlo(mc, kind):
    """Mean, covariance and the Stein cross-covariance of g(u) for (x, u) jointly Gaussian."""
    gen = torch.Generator().manual_seed(10)
    # Joint Gaussian of a 2-D "state" x and a 2-D pre-squash action u.
    A = torch.randn(4, 4, generator=gen, dtype=DT)
    joint_cov = 0.5 * A @ A.T / 4 + 0.2 * torch.eye(4, dtype=DT)
    joint_mean = torch.tensor([0.3, -0.2, 0.7, -1.1], dtype=DT)
    e = torch.tensor([1.5, 0.7], dtype=DT)
    m_u, S_u = joint_mean[2:], joint_cov[2:, 2:]
    mean_g, cov_g, dgain = squash_moments(m_u, S_u, e, kind)
    assert mean_g.shape == (2,) and cov_g.shape == (2, 2) and dgain.shape == (2,)

    xu = mc.sample(joint_mean, joint_cov, N_MC, gen)
    x, u = xu[:, :2], xu[:, 2:]
    g = squash(u, e, kind)
    mc.assert_mean(g, mean_g)
    mc.assert_cov(g, g, cov_g)
    mc.assert_mean(_derivative(u, e, kind), dgain)
    # Stein: Cov[x, g(u)] = Cov[x, u] diag(E[g'(u)]).
    mc.assert_cov(x, g, joint_cov[:2, 2:] * dgain)
    torch.testing.assert_close(cov_g, cov_g.T, rtol=0, atol=1e-15)


@pytest.mark.parametrize("kind", ["sin", "sat"])
def test_squash_moments_deterministic_input(kind):
    """With zero covariance the squashed action is the pointwise squash, with zero spread."""
    m = torch.tensor([0.4, -2.0], dtype=DT)
    e = torch.tensor([2.0, 0.5], dtype=DT)
    mean_g, cov_g, dgain = squash_moments(m, torch.zeros(2, 2, dtype=DT), e, kind)
    torch.testing.assert_close(mean_g, squash(m, e, kind), rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(cov_g, torch.zeros(2, 2, dtype=DT), rtol=0, atol=1e-14)
    torch.testing.assert_close(dgain, _derivative(m, e, kind), rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("kind", ["sin", "sat"])
def test_squash_moments_batched_matches_loop(kind):
    gen = torch.Generator().manual_seed(11)
    means = torch.randn(3, 2, generator=gen, dtype=DT)
    A = torch.randn(3, 2, 2, generator=gen, dtype=DT)
    covs = A @ A.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=DT)
    e = torch.tensor([1.0, 2.0], dtype=DT)
    batched = squash_moments(means, covs, e, kind)
    for b in range(3):
        single = squash_moments(means[b], covs[b], e, kind)
        for got, want in zip(batched, single, strict=True):
            torch.testing.assert_close(got[b], want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("kind", ["sin", "sat"])
def test_squash_moments_gradcheck(kind):
    gen = torch.Generator().manual_seed(12)
    m = torch.randn(2, generator=gen, dtype=DT).requires_grad_(True)
    L = (0.5 * torch.randn(2, 2, generator=gen, dtype=DT)).requires_grad_(True)
    e = torch.tensor([1.3, 0.6], dtype=DT, requires_grad=True)

    def fn(mean, chol, amp):
        cov = chol @ chol.T + 0.05 * torch.eye(2, dtype=DT)
        return squash_moments(mean, cov, amp, kind)

    assert torch.autograd.gradcheck(fn, (m, L, e))
