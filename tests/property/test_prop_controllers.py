"""Properties of safe_pilco.policy.controllers: actions respect the saturation, the moment-matched
joint distribution of state and action is a valid Gaussian, bad input is named."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _props import DT, assert_finite, assert_named_error, assert_psd, gaussians
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco.policy.controllers import LinearController, RBFController


def _controller(kind: str, D: int, F: int, squash: str, seed: int, param_scale: float):
    gen = torch.Generator().manual_seed(seed)
    e = torch.as_tensor(np.random.default_rng(seed).uniform(0.1, 5.0, F), dtype=DT)
    if kind == "linear":
        ctrl = LinearController(D, F, e, squash, generator=gen)
    elif kind == "linear_free":
        ctrl = LinearController(D, F, None, generator=gen)
    else:
        ctrl = RBFController(D, F, 4, e, squash, generator=gen)
    with torch.no_grad():
        for p in ctrl.parameters():
            p.mul_(param_scale)
    return ctrl, (None if kind == "linear_free" else e)


@pytest.mark.parametrize("family", ["linear", "rbf"])  # 200 cases for each controller class
@given(
    case=gaussians(),
    saturated=st.booleans(),
    F=st.integers(1, 2),
    squash=st.sampled_from(["sin", "sat"]),
    seed=st.integers(0, 2**16),
    param_scale=st.sampled_from([0.0, 1e-3, 1.0, 30.0]),
)
def test_controller_moments_are_a_valid_joint_gaussian(
    family, case, saturated, F, squash, seed, param_scale
):
    kind = family if family == "rbf" or saturated else "linear_free"
    D = case.mean.shape[-1]
    ctrl, e = _controller(kind, D, F, squash, seed, param_scale)
    try:
        mean_u, cov_u, cross = ctrl.moment_match(case.mean, case.cov)
    except Exception as exc:  # the property is about which exceptions
        assert not case.valid, f"{case.description}: {exc!r}"
        assert_named_error(exc, ("mean", "cov"))
        return
    assert case.valid, f"{case.description}: invalid input accepted"
    mean_u, cov_u, cross = mean_u.detach(), cov_u.detach(), cross.detach()
    assert_finite(mean_u, cov_u, cross)
    if e is not None:
        assert bool((mean_u.abs() <= e * (1 + 1e-12)).all())
        assert bool((cov_u.diagonal(dim1=-2, dim2=-1) <= e**2 * (1 + 1e-9)).all())
    batch = torch.broadcast_shapes(case.mean.shape[:-1], case.cov.shape[:-2])
    S = case.cov.expand(*batch, D, D)
    J = torch.cat([torch.cat([S, cross], -1), torch.cat([cross.transpose(-1, -2), cov_u], -1)], -2)
    # scale the state and action blocks to order one before checking PSD
    s_x = S.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True).sqrt()
    s_x = torch.where(s_x > 0, s_x, torch.ones_like(s_x)).expand(*batch, D)
    s_u = e if e is not None else cov_u.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True).sqrt()
    s_u = torch.as_tensor(s_u).expand(*batch, F)
    s_u = torch.where(s_u > 0, s_u, torch.ones_like(s_u))
    scale = torch.cat([s_x, s_u], -1)
    assert_psd(J / (scale[..., :, None] * scale[..., None, :]), rtol=1e-7, atol=1e-7)
    # pointwise actions at the mean respect the bound too
    u = ctrl(case.mean).detach()
    assert_finite(u)
    if e is not None:
        assert bool((u.abs() <= e * (1 + 1e-12)).all())
