"""Tests of safe_pilco.policy.costs: pointwise values and exact Gaussian expectations/variances."""

from __future__ import annotations

import math

import pytest
import torch

from safe_pilco import CostSum, QuadraticCost, SaturatingCost

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")
N_MC = 400_000


def _saturating():
    W = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=DT)
    return SaturatingCost(torch.tensor([0.5, -0.3], dtype=DT), W)


def _quadratic():
    W = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=DT)
    return QuadraticCost(torch.tensor([0.2, 0.1], dtype=DT), W)


def _sum_of_saturating():
    """Two saturating costs with full-rank weights (every W_j + W_k is non-singular).

    Rank-deficient weights are covered separately, in
    ``test_cost_sum_variance_with_rank_deficient_weights`` (a library bug, see there).
    """
    c1 = SaturatingCost(torch.tensor([0.5, -0.3], dtype=DT), torch.tensor([2.0, 0.7], dtype=DT))
    c2 = SaturatingCost(
        torch.tensor([-0.4, 0.8], dtype=DT), torch.tensor([[1.5, 0.3], [0.3, 0.4]], dtype=DT)
    )
    return c1 + 0.5 * c2


COSTS = {
    "saturating": _saturating,
    "quadratic": _quadratic,
    "sum": _sum_of_saturating,
}


def test_pointwise_values():
    x = torch.tensor([[0.1, 0.2], [1.0, -1.0]], dtype=DT)
    sat, quad, csum = _saturating(), _quadratic(), _sum_of_saturating()
    for k in range(2):
        d = x[k] - sat.target
        torch.testing.assert_close(
            sat(x)[k], 1 - torch.exp(-0.5 * d @ sat.weights @ d), rtol=1e-14, atol=0
        )
        d = x[k] - quad.target
        torch.testing.assert_close(quad(x)[k], d @ quad.weights @ d, rtol=1e-14, atol=0)
    c1, c2 = csum.costs
    assert csum.weights == [1.0, 0.5]
    torch.testing.assert_close(csum(x), c1(x) + 0.5 * c2(x), rtol=1e-14, atol=0)
    assert bool(((sat(x) >= 0) & (sat(x) <= 1)).all())


@pytest.mark.parametrize("name", list(COSTS))
def test_expected_cost_and_variance_monte_carlo(mc, random_spd, name):
    cost = COSTS[name]()
    gen = torch.Generator().manual_seed(1)
    m = torch.tensor([0.3, 0.1], dtype=DT)
    S = random_spd(2, gen, scale=0.4)
    exp_c, var_c = cost.expected(m, S, return_variance=True)
    assert exp_c.shape == () and var_c.shape == ()
    torch.testing.assert_close(cost.expected(m, S), exp_c, rtol=0, atol=0)
    x = mc.sample(m, S, N_MC, gen)
    c = cost(x)
    mc.assert_mean(c[:, None], exp_c[None])
    mc.assert_cov(c[:, None], c[:, None], var_c[None, None])


def test_quadratic_closed_form():
    """E[c] = tr(WS) + dᵀWd, Var[c] = 2 tr(WSWS) + 4 dᵀWSWd (Gaussian quadratic forms)."""
    cost = _quadratic()
    m = torch.tensor([1.0, -0.5], dtype=DT)
    S = torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=DT)
    W, d = cost.weights, m - cost.target
    exp_c, var_c = cost.expected(m, S, return_variance=True)
    torch.testing.assert_close(exp_c, torch.trace(W @ S) + d @ W @ d, rtol=1e-14, atol=0)
    torch.testing.assert_close(
        var_c, 2 * torch.trace(W @ S @ W @ S) + 4 * d @ W @ S @ W @ d, rtol=1e-14, atol=0
    )


def test_saturating_closed_form_and_limits():
    cost = _saturating()
    m = torch.tensor([1.0, -0.5], dtype=DT)
    S = torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=DT)
    W, d = cost.weights, m - cost.target
    eye = torch.eye(2, dtype=DT)
    want = 1 - torch.linalg.det(eye + S @ W) ** -0.5 * torch.exp(
        -0.5 * d @ W @ torch.linalg.inv(eye + S @ W) @ d
    )
    torch.testing.assert_close(cost.expected(m, S), want, rtol=1e-13, atol=0)
    # Zero covariance: the pointwise cost and zero variance.
    e0, v0 = cost.expected(m, torch.zeros(2, 2, dtype=DT), return_variance=True)
    torch.testing.assert_close(e0, cost(m), rtol=1e-14, atol=0)
    torch.testing.assert_close(v0, torch.zeros((), dtype=DT), rtol=0, atol=1e-15)
    # A singular (rank-one) state covariance is allowed.
    v = torch.tensor([0.6, -0.2], dtype=DT)
    e1 = cost.expected(m, torch.outer(v, v))
    assert bool(torch.isfinite(e1)) and 0.0 <= float(e1) <= 1.0


@pytest.mark.parametrize("name", list(COSTS))
def test_batched_matches_loop(random_spd, name):
    cost = COSTS[name]()
    gen = torch.Generator().manual_seed(2)
    means = torch.randn(3, 2, generator=gen, dtype=DT)
    covs = torch.stack([random_spd(2, gen, scale=s) for s in (0.1, 0.5, 1.5)])
    exp_c, var_c = cost.expected(means, covs, return_variance=True)
    assert exp_c.shape == (3,) and var_c.shape == (3,)
    for k in range(3):
        e, v = cost.expected(means[k], covs[k], return_variance=True)
        torch.testing.assert_close(exp_c[k], e, rtol=1e-12, atol=0)
        torch.testing.assert_close(var_c[k], v, rtol=1e-12, atol=0)
    # A shared covariance broadcasts against several means.
    exp_b = cost.expected(means, covs[1])
    for k in range(3):
        torch.testing.assert_close(exp_b[k], cost.expected(means[k], covs[1]), rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", list(COSTS))
def test_expected_gradcheck(name):
    cost = COSTS[name]()
    gen = torch.Generator().manual_seed(3)
    m = torch.randn(2, generator=gen, dtype=DT).requires_grad_(True)
    L = (0.5 * torch.randn(2, 2, generator=gen, dtype=DT)).requires_grad_(True)

    def fn(mean, chol):
        return cost.expected(
            mean, chol @ chol.T + 0.05 * torch.eye(2, dtype=DT), return_variance=True
        )

    assert torch.autograd.gradcheck(fn, (m, L))


def test_cost_sum_flattens_and_scales():
    c1, c2 = _saturating(), _quadratic()
    total = 2.0 * (c1 + c2) + c1
    assert len(total.costs) == 3 and total.weights == [2.0, 2.0, 1.0]
    m = torch.tensor([0.1, 0.4], dtype=DT)
    S = 0.2 * torch.eye(2, dtype=DT)
    torch.testing.assert_close(
        total.expected(m, S), 3 * c1.expected(m, S) + 2 * c2.expected(m, S), rtol=1e-14, atol=0
    )
    # Single part of any kind: variance scales with the square of the weight.
    single = 3.0 * c2
    _, v = single.expected(m, S, return_variance=True)
    torch.testing.assert_close(
        v, 9.0 * c2.expected(m, S, return_variance=True)[1], rtol=1e-14, atol=0
    )
    # Mixed kinds: the variance is not available in closed form.
    with pytest.raises(NotImplementedError, match="SaturatingCost"):
        (c1 + c2).expected(m, S, return_variance=True)


def _gauss_exp_1d(m, s2, a, t):
    """``E[exp(-½ a (x - t)²)]`` for ``x ~ N(m, s2)`` (1-D closed form)."""
    return (1.0 + a * s2) ** -0.5 * math.exp(-0.5 * a * (m - t) ** 2 / (1.0 + a * s2))


def test_cost_sum_variance_with_rank_deficient_weights():
    """Both parts weight only x_0 (W = diag(a, 0)), so every W_j + W_k is singular.

    Oracle: the cost depends on x_0 alone, so its law is that of the 1-D marginal
    N(m_0, S_00); the variance follows from the 1-D closed form of E[e_j e_k] (product of two
    Gaussian-shaped terms). The call is repeated a few hundred times, with small float64
    allocations freed in between: ``CostSum.moments`` completes the square with
    ``torch.linalg.lstsq`` (default CPU driver ``gelsy``), whose pivot array is uninitialised
    memory in this torch build (pytorch/pytorch#71222, #187411), so on rank-deficient matrices
    its result depends on what was freed before. Every call must give the same, exact value.
    """
    a1, t1, a2, t2, w1, w2 = 2.0, 0.5, 1.0, -0.4, 1.0, 2.0
    c1 = SaturatingCost(torch.tensor([t1, -0.3], dtype=DT), torch.tensor([a1, 0.0], dtype=DT))
    c2 = SaturatingCost(torch.tensor([t2, 0.8], dtype=DT), torch.tensor([a2, 0.0], dtype=DT))
    cost = CostSum([c1, c2], [w1, w2])
    m = torch.tensor([0.3, 0.1], dtype=DT)
    S = torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=DT)
    m0, s0 = 0.3, 0.3
    e1, e2 = _gauss_exp_1d(m0, s0, a1, t1), _gauss_exp_1d(m0, s0, a2, t2)
    # exp(-½ a1 (x-t1)² - ½ a2 (x-t2)²) = exp(-½ κ) exp(-½ (a1+a2) (x - t̄)²).
    t_bar = (a1 * t1 + a2 * t2) / (a1 + a2)
    kappa = a1 * a2 / (a1 + a2) * (t1 - t2) ** 2
    e12 = math.exp(-0.5 * kappa) * _gauss_exp_1d(m0, s0, a1 + a2, t_bar)
    e11, e22 = _gauss_exp_1d(m0, s0, 2 * a1, t1), _gauss_exp_1d(m0, s0, 2 * a2, t2)
    want_mean = w1 * (1 - e1) + w2 * (1 - e2)
    want_var = w1**2 * (e11 - e1**2) + w2**2 * (e22 - e2**2) + 2 * w1 * w2 * (e12 - e1 * e2)
    sizes = [*range(1, 65), 96, 128]
    got = []
    for i in range(10 * len(sizes)):
        junk = [torch.full((sizes[i % len(sizes)],), 1.0, dtype=DT) for _ in range(4)]
        del junk
        exp_c, var_c = cost.expected(m, S, return_variance=True)
        assert float(exp_c) == pytest.approx(want_mean, rel=1e-12)
        got.append(float(var_c))
    wrong = [(i, v) for i, v in enumerate(got) if v != pytest.approx(want_var, rel=1e-10)]
    assert not wrong, (
        f"{len(wrong)} of {len(got)} calls gave a wrong variance (exact {want_var}): {wrong[:3]}"
    )


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("name", list(COSTS))
def test_expected_rejects_bad_input(name):
    cost = COSTS[name]()
    m, S = torch.zeros(2, dtype=DT), torch.eye(2, dtype=DT)
    with pytest.raises(ValueError, match=r"mean: expected shape \(\.\.\., 2\) .*got \(3,\)"):
        cost.expected(torch.zeros(3, dtype=DT), S)
    with pytest.raises(ValueError, match=r"cov: expected shape \(\.\.\., 2, 2\) .*got \(3, 3\)"):
        cost.expected(m, torch.eye(3, dtype=DT))
    with pytest.raises(
        ValueError, match=r"cov: covariance of shape \(2, 2\) is not positive semi-definite"
    ):
        cost.expected(m, torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=DT))
    with pytest.raises(ValueError, match="mean: expected finite values"):
        cost.expected(torch.tensor([math.nan, 0.0], dtype=DT), S)
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 2\)"):
        cost(torch.zeros(4, 3, dtype=DT))


def test_constructors_reject_bad_arguments():
    t = torch.zeros(2, dtype=DT)
    with pytest.raises(ValueError, match=r"target: expected shape \(D,\), got \(1, 2\)"):
        SaturatingCost(t[None], torch.eye(2, dtype=DT))
    with pytest.raises(
        ValueError, match=r"weights: expected shape \(2, 2\) or \(2,\), got \(3, 3\)"
    ):
        QuadraticCost(t, torch.eye(3, dtype=DT))
    with pytest.raises(ValueError, match="weights: expected a symmetric matrix"):
        SaturatingCost(t, torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=DT))
    with pytest.raises(ValueError, match="weights: expected a positive semi-definite matrix"):
        QuadraticCost(t, torch.tensor([1.0, -1.0], dtype=DT))
    with pytest.raises(ValueError, match="target: expected finite values"):
        SaturatingCost(torch.tensor([math.inf, 0.0], dtype=DT), torch.eye(2, dtype=DT))
    with pytest.raises(ValueError, match="costs: expected parts on the same state dimension"):
        CostSum(
            [
                SaturatingCost(t, torch.eye(2, dtype=DT)),
                SaturatingCost(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT)),
            ]
        )
    with pytest.raises(ValueError, match="weights: expected 1 values, got 2"):
        CostSum([SaturatingCost(t, torch.eye(2, dtype=DT))], [1.0, 2.0])
