"""Properties of safe_pilco.moments: the moment-matched joint distributions are valid Gaussians.

For ``x ~ N(m, S)`` the functions return exact moments of ``(x, f(x))``, so the JOINT covariance
``[[S, Cov[x, f]], [Cov[f, x], Cov[f]]]`` must be positive semi-definite (to round-off), squashed
means lie within the amplitude and trigonometric features within [-1, 1].
"""

from __future__ import annotations

import numpy as np
import torch
from _props import DT, assert_finite, assert_psd, gaussians
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco import MGPR
from safe_pilco.moments import se_moment_match, squash_moments
from safe_pilco.moments.trig import trig_moments


def _joint(S: torch.Tensor, C: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    batch = torch.broadcast_shapes(S.shape[:-2], C.shape[:-2], V.shape[:-2])
    S, C, V = (t.expand(*batch, *t.shape[-2:]) for t in (S, C, V))
    return torch.cat([torch.cat([S, C], -1), torch.cat([C.transpose(-1, -2), V], -1)], -2)


def _psd_blocks(J: torch.Tensor, first: int, second_scale: torch.Tensor | float, rtol: float):
    """PSD after scaling each block to order one: rows/columns ``:first`` by the largest input
    standard deviation, the rest by ``second_scale`` (the scales of the blocks differ by up to
    1e12, so a check relative to the largest entry would not see errors in the small block)."""
    d = J.diagonal(dim1=-2, dim2=-1)
    s_in = d[..., :first].amax(-1, keepdim=True).sqrt()
    s_in = torch.where(s_in > 0, s_in, torch.ones_like(s_in))
    s_out = torch.as_tensor(second_scale, dtype=J.dtype).expand(*d.shape[:-1], d.shape[-1] - first)
    scale = torch.cat([s_in.expand(*d.shape[:-1], first), s_out], -1)
    assert_psd(J / (scale[..., :, None] * scale[..., None, :]), rtol=rtol, atol=rtol)


_GPS = {}


def _gp(E: int, D: int) -> MGPR:
    if (E, D) not in _GPS:
        gen = torch.Generator().manual_seed(E * 10 + D)
        X = torch.rand(6, E, generator=gen, dtype=DT) * 2 - 1
        Y = torch.sin(3 * X[:, :1] + X.sum(-1, keepdim=True)).expand(6, D).clone()
        Y = Y + 0.05 * torch.randn(6, D, generator=gen, dtype=DT)
        _GPS[(E, D)] = MGPR(X, Y, lengthscales=torch.full((D, E), 0.7, dtype=DT))
    return _GPS[(E, D)]


@given(case=gaussians(max_dim=3, allow_invalid=False), D=st.integers(1, 2))
def test_se_moment_match_gives_a_valid_joint_gaussian(case, D):
    gp = _gp(case.mean.shape[-1], D)
    mean_f, cov_f, cross = se_moment_match(case.mean, case.cov, gp.posterior_terms())
    assert_finite(mean_f, cov_f, cross)
    sf2 = gp.signal_variance
    # |E f| <= Σ|β| σ_f² ... simpler and exact: Var f_a <= E f_a² <= sup f_a² + σ²_f,a
    bound = (gp.posterior_terms().beta.abs().sum(-1) * sf2) ** 2 + sf2
    assert bool((cov_f.diagonal(dim1=-2, dim2=-1) <= bound * (1 + 1e-9)).all())
    _psd_blocks(_joint(case.cov, cross, cov_f), case.mean.shape[-1], sf2.sqrt(), rtol=1e-7)


@given(
    case=gaussians(max_dim=3, allow_invalid=False),
    kind=st.sampled_from(["sin", "sat"]),
    seed=st.integers(0, 2**16),
)
def test_squash_moments_are_bounded_and_jointly_psd(case, kind, seed):
    F = case.mean.shape[-1]
    e = torch.as_tensor(np.random.default_rng(seed).uniform(1e-3, 10.0, F), dtype=DT)
    mean_g, cov_g, dgain = squash_moments(case.mean, case.cov, e, kind)
    assert_finite(mean_g, cov_g, dgain)
    assert bool((mean_g.abs() <= e * (1 + 1e-12)).all())
    assert bool((cov_g.diagonal(dim1=-2, dim2=-1) <= e**2 * (1 + 1e-9)).all())
    assert bool((dgain.abs() <= e * (1.5 if kind == "sat" else 1.0) * (1 + 1e-12)).all())
    cross = case.cov * dgain[..., None, :]  # Cov[u, g(u)] by Stein's lemma
    _psd_blocks(_joint(case.cov, cross, cov_g), F, e, rtol=1e-7)


@given(case=gaussians(max_dim=3, allow_invalid=False), seed=st.integers(0, 2**16))
def test_trig_moments_are_bounded_and_psd(case, seed):
    D = case.mean.shape[-1]
    rng = np.random.default_rng(seed)
    angles = sorted(rng.choice(D, size=int(rng.integers(1, D + 1)), replace=False).tolist())
    mean_phi, cov_phi, cross = trig_moments(case.mean, case.cov, angles)
    assert_finite(mean_phi, cov_phi, cross)
    K = len(angles)
    assert bool((mean_phi[..., D:].abs() <= 1 + 1e-12).all())
    assert bool((cov_phi.diagonal(dim1=-2, dim2=-1)[..., D:] <= 1 + 1e-12).all())
    torch.testing.assert_close(cross, cov_phi[..., :D, :], rtol=0, atol=0)
    # sin² + cos² = 1: the variances of sin θ and cos θ sum to 1 - |E[(sin, cos)]|²
    v = cov_phi.diagonal(dim1=-2, dim2=-1)[..., D:]
    m = mean_phi[..., D:]
    total = v[..., :K] + v[..., K:] + m[..., :K] ** 2 + m[..., K:] ** 2
    torch.testing.assert_close(total, torch.ones_like(total), rtol=0, atol=1e-12)
    # PSD to round-off of the sin/cos scale (1): Var[cos θ] ≈ σ⁴/2 at small σ² comes out of a
    # cancellation (E[cos²] - E[cos]², both ≈ 1), so its relative error is not small.
    # Large angles carry an absolute rounding error of about eps * |m| into sin and cos.
    slack = 4 * torch.finfo(DT).eps * max(1.0, float(case.mean.abs().max()))
    assert_psd(cov_phi, rtol=1e-9, atol=slack)
