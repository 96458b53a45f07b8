"""CUDA: the GP models, the controllers and PILCO follow the device of their tensors.

Skipped without a GPU (this project's CI machine has none); run on a GPU machine with
``python -m pytest tests/test_device.py``.
"""

from __future__ import annotations

import pytest
import torch

from safe_pilco import MGPR, PILCO, RBFController, SaturatingCost
from safe_pilco.models import SparseMGPR

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA GPU (torch.cuda.is_available() is False)"
)
DT = torch.float64


def _problem(device: str, sparse: bool):
    gen = torch.Generator().manual_seed(0)
    D, F, n = 3, 1, 60
    X = torch.randn(n, D + F, generator=gen, dtype=DT)
    Y = 0.1 * torch.sin(X[:, :D] + X[:, D:])
    hyper = {
        "lengthscales": torch.full((D + F,), 1.5, dtype=DT),
        "signal_variance": torch.full((D,), 0.01, dtype=DT),
        "noise_variance": torch.full((D,), 1e-4, dtype=DT),
    }
    X, Y = X.to(device), Y.to(device)
    model = SparseMGPR(X, Y, inducing=X[:20], **hyper) if sparse else MGPR(X, Y, **hyper)
    ctrl = RBFController(D, F, 10, 1.0, generator=torch.Generator().manual_seed(1)).to(device)
    cost = SaturatingCost(
        torch.ones(D, dtype=DT, device=device), torch.eye(D, dtype=DT, device=device)
    )
    m0 = torch.zeros(D, dtype=DT, device=device)
    return PILCO(model, ctrl, cost, 8, m0, 0.01 * torch.eye(D, dtype=DT, device=device))


@pytest.mark.parametrize("sparse", [False, True])
def test_expected_cost_and_gradient_on_cuda_match_the_cpu(sparse: bool) -> None:
    results = {}
    for device in ("cpu", "cuda"):
        pilco = _problem(device, sparse)
        value = pilco.expected_cost()
        assert value.device.type == device
        grads = torch.autograd.grad(value, list(pilco.controller.parameters()))
        results[device] = (value.detach().cpu(), [g.cpu() for g in grads])
    torch.testing.assert_close(results["cuda"][0], results["cpu"][0], rtol=1e-9, atol=1e-12)
    for g_gpu, g_cpu in zip(results["cuda"][1], results["cpu"][1], strict=True):
        torch.testing.assert_close(g_gpu, g_cpu, rtol=1e-7, atol=1e-10)


def test_fit_and_policy_search_on_cuda() -> None:
    pilco = _problem("cuda", sparse=False)
    pilco.model.fit(restarts=2, maxiter=10, seed=0)
    result = pilco.optimize_policy(maxiter=5, restarts=2, seed=0)
    assert result.expected_cost < float("inf")
    assert next(pilco.controller.parameters()).device.type == "cuda"
