"""The textbook references against Monte Carlo, and the fast paths against the references."""

from __future__ import annotations

import doctest

import pytest
import torch

from safe_pilco.moments import reference
from safe_pilco.moments.squash import squash_moments
from safe_pilco.moments.trig import trig_features, trig_moments

DT = torch.float64


def _gaussian(dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    m = torch.randn(dim, generator=gen, dtype=DT)
    A = torch.randn(dim, dim, generator=gen, dtype=DT)
    return m, 0.3 * A @ A.T / dim + 0.05 * torch.eye(dim, dtype=DT)


def test_the_doctests_run() -> None:
    assert doctest.testmod(reference).failed == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_gsin_against_monte_carlo(mc, seed: int) -> None:
    m, S = _gaussian(3, seed)
    e = torch.tensor([1.0, 2.0, 0.5], dtype=DT)
    mean, cov, cross = reference.gsin(m, S, e)
    torch.manual_seed(seed)
    u = torch.distributions.MultivariateNormal(m, S).sample((200_000,))
    g = e * torch.sin(u)
    mc.assert_mean(g, mean)
    mc.assert_cov(g, g, cov)
    mc.assert_cov(u, g, cross)


@pytest.mark.parametrize("seed", [0, 1])
def test_gtrig_against_monte_carlo(mc, seed: int) -> None:
    torch.manual_seed(seed)
    m, S = _gaussian(4, seed)
    mean, cov, cross = reference.gtrig(m, S, [1, 3])
    x = torch.distributions.MultivariateNormal(m, S).sample((200_000,))
    phi = trig_features(x, [1, 3])
    mc.assert_mean(phi, mean)
    mc.assert_cov(phi, phi, cov)
    mc.assert_cov(x, phi, cross)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_squash_moments_equal_the_reference(seed: int) -> None:
    m, S = _gaussian(3, seed)
    e = torch.tensor([1.0, 2.0, 0.5], dtype=DT)
    mean, cov, dgain = squash_moments(m, S, e, "sin")
    r_mean, r_cov, r_cross = reference.gsin(m, S, e)
    torch.testing.assert_close(mean, r_mean, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(cov, r_cov, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(S * dgain, r_cross, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("angles", [[0], [1, 3], [0, 1, 2, 3]])
def test_trig_moments_equal_the_reference(angles: list[int]) -> None:
    m, S = _gaussian(4, 3)
    got = trig_moments(m, S, angles)
    for value, want in zip(got, reference.gtrig(m, S, angles), strict=True):
        torch.testing.assert_close(value, want, rtol=1e-12, atol=1e-14)
