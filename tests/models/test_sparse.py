"""Tests of safe_pilco.models.sparse.SparseMGPR (FITC): evidence, predictive, moment matching."""

from __future__ import annotations

import math

import pytest
import torch

from safe_pilco import MGPR
from safe_pilco.models import SparseMGPR

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")
N_MC = 200_000


def _gram(A, B, ell, sf2):
    d = (A[:, None, :] - B[None, :, :]) / ell
    return sf2 * torch.exp(-0.5 * (d * d).sum(-1))


def _data(n=40, E=3, D=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(n, E, generator=gen, dtype=DT)
    W = torch.randn(E, D, generator=gen, dtype=DT)
    Y = torch.sin(X @ W) + 0.05 * torch.randn(n, D, generator=gen, dtype=DT)
    return X, Y


def _hyper(E=3, D=2):
    ell = torch.linspace(0.8, 1.6, D * E, dtype=DT).reshape(D, E)
    return ell, torch.linspace(0.7, 1.2, D, dtype=DT), torch.linspace(0.01, 0.03, D, dtype=DT)


def _sparse(n=40, M=12, seed=0, **kwargs):
    X, Y = _data(n, seed=seed)
    ell, sf2, sn2 = _hyper()
    return SparseMGPR(X, Y, M, None, ell, sf2, sn2, seed=seed, **kwargs)


def _fitc_reference(model: SparseMGPR, x):
    """Dense FITC from the textbook formulas (explicit inverses): evidence, mean, variance."""
    X, Y, Z = model.X, model.Y, model.inducing.detach()
    ell, sf2, sn2 = (
        model.lengthscales.detach(),
        model.signal_variance.detach(),
        model.noise_variance.detach(),
    )
    lml, means, varis = [], [], []
    for a in range(model.output_dim):
        kzz = _gram(Z, Z, ell[a], sf2[a]) + model.jitter * sf2[a] * torch.eye(Z.shape[0], dtype=DT)
        kxz = _gram(X, Z, ell[a], sf2[a])
        q_xx = kxz @ torch.linalg.inv(kzz) @ kxz.T
        lam = torch.diag(sf2[a] - q_xx.diagonal() + sn2[a])
        cov = q_xx + lam
        mvn = torch.distributions.MultivariateNormal(torch.zeros(X.shape[0], dtype=DT), cov)
        lml.append(mvn.log_prob(Y[:, a]))
        sigma = torch.linalg.inv(kzz + kxz.T @ torch.linalg.inv(lam) @ kxz)
        ksz = _gram(x, Z, ell[a], sf2[a])
        means.append(ksz @ sigma @ kxz.T @ torch.linalg.inv(lam) @ Y[:, a])
        m_mat = torch.linalg.inv(kzz) - sigma
        varis.append(sf2[a] - ((ksz @ m_mat) * ksz).sum(-1))
    return torch.stack(lml), torch.stack(means, -1), torch.stack(varis, -1)


def test_evidence_and_predictive_match_dense_fitc() -> None:
    model = _sparse()
    x = torch.randn(7, 3, generator=torch.Generator().manual_seed(5), dtype=DT)
    lml, mean, var = _fitc_reference(model, x)
    torch.testing.assert_close(model.log_marginal_likelihood().detach(), lml, rtol=1e-8, atol=1e-8)
    m, v = model.predict(x)
    torch.testing.assert_close(m, mean, rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(v, var, rtol=1e-6, atol=1e-8)


def test_inducing_at_the_training_inputs_reproduces_the_exact_gp(random_spd) -> None:
    X, Y = _data(n=25)
    ell, sf2, sn2 = _hyper()
    exact = MGPR(X, Y, ell, sf2, sn2)
    sparse = SparseMGPR(
        X, Y, inducing=X, lengthscales=ell, signal_variance=sf2, noise_variance=sn2, jitter=0.0
    )
    torch.testing.assert_close(
        sparse.log_marginal_likelihood().detach(),
        exact.log_marginal_likelihood().detach(),
        rtol=1e-6,
        atol=1e-6,
    )
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    for got, want in zip(sparse.predict(x), exact.predict(x), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    gen = torch.Generator().manual_seed(2)
    m = torch.randn(3, generator=gen, dtype=DT) * 0.5
    S = random_spd(3, gen, scale=0.3)
    for got, want in zip(sparse.moment_match(m, S), exact.moment_match(m, S), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)


def test_moment_match_against_monte_carlo_of_the_sparse_predictive(random_spd, mc) -> None:
    model = _sparse(M=10)
    gen = torch.Generator().manual_seed(3)
    m = torch.randn(3, generator=gen, dtype=DT) * 0.5
    S = random_spd(3, gen, scale=0.5)
    x = mc.sample(m, S, N_MC, torch.Generator().manual_seed(11))
    mean_f, cov_f, cross = model.moment_match(m, S)
    mu, var = model.predict(x)
    mc.assert_mean(mu, mean_f)
    mc.assert_cov(mu, mu, cov_f, extra=torch.diag_embed(var))
    mc.assert_cov(x, mu, cross)


def test_moment_match_gradcheck() -> None:
    model = _sparse(n=15, M=5)
    gen = torch.Generator().manual_seed(4)
    m = (0.3 * torch.randn(3, generator=gen, dtype=DT)).requires_grad_(True)
    L = torch.randn(3, 3, generator=gen, dtype=DT) * 0.4
    L.requires_grad_(True)

    def fn(m, L):
        return model.moment_match(m, L @ L.T + 0.05 * torch.eye(3, dtype=DT))

    assert torch.autograd.gradcheck(fn, (m, L))


def test_fit_improves_the_fitc_evidence_and_moves_the_inducing_inputs() -> None:
    X, Y = _data(n=120)
    model = SparseMGPR(X, Y, num_inducing=15, seed=1)
    z0 = model.inducing.detach().clone()
    before = float(model.log_marginal_likelihood().detach().sum())
    result = model.fit(restarts=2, maxiter=40, seed=0)
    after = float(model.log_marginal_likelihood().detach().sum())
    assert after > before + 1.0
    assert math.isclose(float(result.log_marginal_likelihood.sum()), after, rel_tol=1e-9)
    assert (model.inducing.detach() - z0).abs().max() > 1e-3
    # the best restart is shared by the outputs (the inducing inputs are shared)
    assert len(set(result.best_restart.tolist())) == 1
    # a sparse model trained on 120 points predicts held-out data about as well as the exact GP
    Xt, Yt = _data(n=200, seed=9)
    exact = MGPR(X, Y)
    exact.fit(restarts=1, maxiter=60, seed=0)
    err_sparse = (model.predict(Xt)[0] - Yt).square().mean()
    err_exact = (exact.predict(Xt)[0] - Yt).square().mean()
    assert err_sparse < 2.0 * err_exact + 0.01


def test_set_data_keeps_the_inducing_inputs_and_invalidates_the_cache() -> None:
    model = _sparse()
    x = torch.zeros(1, 3, dtype=DT)
    before = model.predict(x)[0].clone()
    X, Y = _data(n=30, seed=7)
    model.set_data(X, Y)
    assert model.num_inducing == 12
    assert not torch.allclose(model.predict(x)[0], before)


def test_bad_arguments_name_themselves() -> None:
    X, Y = _data(n=10)
    with pytest.raises(ValueError, match="num_inducing"):
        SparseMGPR(X, Y, num_inducing=11)
    with pytest.raises(ValueError, match="num_inducing"):
        SparseMGPR(X, Y, num_inducing=0)
    with pytest.raises(ValueError, match="num_inducing, inducing"):
        SparseMGPR(X, Y)
    with pytest.raises(ValueError, match=r"inducing: expected shape \(M, 3\)"):
        SparseMGPR(X, Y, inducing=torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ValueError, match="inducing"):
        SparseMGPR(X, Y, inducing=torch.full((4, 3), math.nan, dtype=DT))
    with pytest.raises(ValueError, match="jitter"):
        SparseMGPR(X, Y, num_inducing=3, jitter=-1.0)
    model = SparseMGPR(X, Y, num_inducing=3)
    with pytest.raises(ValueError, match="x"):
        model.predict(torch.zeros(2, 4, dtype=DT))
