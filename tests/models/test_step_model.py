"""The GP's one-step prediction in raw units: mean and variance against MGPR.predict, Jacobians
against finite differences, the exact and the sparse GP."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safe_pilco.models import MGPR, GPStepModel
from safe_pilco.transforms import StateNormalizer


@pytest.fixture(scope="module")
def gp(double_integrator_gp: MGPR) -> MGPR:
    """The double-integrator GP of ``tests/conftest.py`` (state px, py, vx, vy; action ax, ay)."""
    return double_integrator_gp


def test_gp_step_model_jacobians_match_finite_differences(gp: MGPR) -> None:
    norm = StateNormalizer(
        torch.tensor([0.3, -0.2, 0.1, 0.0], dtype=torch.float64),
        torch.tensor([2.0, 1.5, 0.5, 0.8], dtype=torch.float64),
    )
    step = GPStepModel(gp, norm)
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform(-1, 1, size=(3, 4)))
    u = torch.as_tensor(rng.uniform(-1, 1, size=(3, 2)))
    mean, var, jx, ju = step.linearize(x, u)
    z = norm.normalize(x)
    m_ref, v_ref = gp.predict(torch.cat([z, u], -1))
    torch.testing.assert_close(mean, norm.to_raw(z + m_ref))
    torch.testing.assert_close(var, norm.scale**2 * (v_ref + gp.noise_variance.detach()))
    # central differences: truncation ~eps², round-off of the kernel's squared distances ~1e-14/eps
    eps = 1e-4
    for j in range(2):
        e = eps * torch.eye(2, dtype=torch.float64)[j]
        fd = (step.predict(x, u + e)[0] - step.predict(x, u - e)[0]) / (2 * eps)
        torch.testing.assert_close(ju[..., j], fd, atol=1e-7, rtol=1e-5)
    for j in range(4):
        e = eps * torch.eye(4, dtype=torch.float64)[j]
        fd = (step.predict(x + e, u)[0] - step.predict(x - e, u)[0]) / (2 * eps)
        torch.testing.assert_close(jx[..., j], fd, atol=1e-7, rtol=1e-5)


def test_gp_step_model_works_with_the_sparse_gp(gp: MGPR) -> None:
    from safe_pilco.models import SparseMGPR

    sparse = SparseMGPR(gp.X, gp.Y, num_inducing=20)
    step = GPStepModel(sparse)
    x = torch.tensor([[0.5, -0.2, 0.3, 0.1]], dtype=torch.float64)
    u = torch.tensor([[0.2, -0.4]], dtype=torch.float64)
    mean, var, _, ju = step.linearize(x, u)
    m_ref, v_ref = sparse.predict(torch.cat([x, u], -1))
    torch.testing.assert_close(mean, x + m_ref)
    torch.testing.assert_close(var, v_ref + sparse.noise_variance.detach())
    eps = 1e-4
    e = torch.tensor([eps, 0.0], dtype=torch.float64)
    fd = (step.predict(x, u + e)[0] - step.predict(x, u - e)[0]) / (2 * eps)
    torch.testing.assert_close(ju[..., 0], fd, atol=1e-7, rtol=1e-5)
