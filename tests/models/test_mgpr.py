"""Tests of safe_pilco.models.mgpr.MGPR: prediction, exact moment matching, fitting, validation."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from safe_pilco import MGPR, FitResult

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")
N_MC = 200_000


# --------------------------------------------------------------------------------- helpers
def _gram(A, B, ell, sf2):
    d = (A[:, None, :] - B[None, :, :]) / ell
    return sf2 * torch.exp(-0.5 * (d * d).sum(-1))


def _reference_predict(model: MGPR, x):
    """Textbook GP posterior of the latent f (explicit inverse), ``x: (m, E)`` -> ``(m, D)``."""
    X, Y = model.X, model.Y
    ell, sf2, sn2 = (
        model.lengthscales.detach(),
        model.signal_variance.detach(),
        model.noise_variance.detach(),
    )
    means, varis = [], []
    for a in range(model.output_dim):
        Kinv = torch.linalg.inv(
            _gram(X, X, ell[a], sf2[a]) + sn2[a] * torch.eye(X.shape[0], dtype=DT)
        )
        ks = _gram(x, X, ell[a], sf2[a])
        means.append(ks @ Kinv @ Y[:, a])
        varis.append(sf2[a] - ((ks @ Kinv) * ks).sum(-1))
    return torch.stack(means, -1), torch.stack(varis, -1)


def _reference_objective(model: MGPR, curb: bool = True):
    """Penalised negative log evidence per output, from the documented formula (independent)."""
    X, Y = model.X, model.Y
    ell, sf2, sn2 = (
        model.lengthscales.detach(),
        model.signal_variance.detach(),
        model.noise_variance.detach(),
    )
    log_x_std = X.std(0).log()
    out = []
    for a in range(model.output_dim):
        K = _gram(X, X, ell[a], sf2[a]) + sn2[a] * torch.eye(X.shape[0], dtype=DT)
        mvn = torch.distributions.MultivariateNormal(torch.zeros(X.shape[0], dtype=DT), K)
        obj = -mvn.log_prob(Y[:, a])
        if curb:
            obj = obj + (((ell[a].log() - log_x_std) / math.log(100.0)) ** 30).sum()
            obj = obj + ((0.5 * (sf2[a].log() - sn2[a].log())) / math.log(500.0)) ** 30
        out.append(obj)
    return torch.stack(out)


def _check_moment_match_mc(model, m, S, x, mc):
    """MC oracle: ``x`` samples N(m, S); latent f has Cov = Cov[μ(x)] + diag E[σ²(x)]."""
    mean_f, cov_f, cross = model.moment_match(m, S)
    D, E = model.output_dim, model.input_dim
    assert mean_f.shape == (D,) and cov_f.shape == (D, D) and cross.shape == (E, D)
    mu, var = model.predict(x)
    mc.assert_mean(mu, mean_f)
    mc.assert_cov(mu, mu, cov_f, extra=torch.diag_embed(var))
    mc.assert_cov(x, mu, cross)
    return mean_f, cov_f, cross


# ------------------------------------------------------------------------------- predict
def test_predict_matches_textbook_posterior(make_mgpr):
    model = make_mgpr(n=25, E=3, D=2, seed=1)
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, 4, 3, generator=gen, dtype=DT)
    mean, var = model.predict(x)
    assert mean.shape == (2, 4, 2) and var.shape == (2, 4, 2)
    r_mean, r_var = _reference_predict(model, x.reshape(-1, 3))
    torch.testing.assert_close(mean.reshape(-1, 2), r_mean, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(var.reshape(-1, 2), r_var, rtol=1e-8, atol=1e-10)
    assert bool((var >= 0).all())


def test_predict_gradcheck_in_x(make_mgpr):
    model = make_mgpr(n=8, E=2, D=2, seed=3)
    x = torch.randn(3, 2, generator=torch.Generator().manual_seed(4), dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(model.predict, (x,))


# ------------------------------------------------------------------------ moment matching
def test_moment_match_matches_naive_gp0(make_mgpr, gp0_reference, random_spd):
    model = make_mgpr(n=10, E=3, D=2, seed=5)
    gen = torch.Generator().manual_seed(6)
    m = 0.5 * torch.randn(3, generator=gen, dtype=DT)
    S = random_spd(3, gen, scale=0.5)
    got = model.moment_match(m, S)
    want = gp0_reference(
        model.X,
        model.Y,
        model.lengthscales.detach(),
        model.signal_variance.detach(),
        model.noise_variance.detach(),
        m,
        S,
    )
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-9 * float(w.abs().max()))


def test_moment_match_singular_cov_matches_naive_gp0(make_mgpr, gp0_reference):
    """Joint [x, u] covariance of a linear controller (rank 2 of 3): no S⁻¹ is needed."""
    model = make_mgpr(n=10, E=3, D=2, seed=7)
    A = torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=DT)
    W = torch.tensor([[0.8, -0.5]], dtype=DT)
    S = torch.cat([torch.cat([A, A @ W.T], 1), torch.cat([W @ A, W @ A @ W.T], 1)], 0)
    assert torch.linalg.matrix_rank(S) == 2
    m = torch.tensor([0.2, -0.1, 0.3], dtype=DT)
    got = model.moment_match(m, S)
    want = gp0_reference(
        model.X,
        model.Y,
        model.lengthscales.detach(),
        model.signal_variance.detach(),
        model.noise_variance.detach(),
        m,
        S,
    )
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-9 * float(w.abs().max()))


def test_moment_match_monte_carlo_full_rank(make_mgpr, random_spd, mc):
    model = make_mgpr(n=30, E=3, D=2, seed=8)
    gen = torch.Generator().manual_seed(9)
    m = torch.tensor([0.3, -0.4, 0.1], dtype=DT)
    S = random_spd(3, gen, scale=0.6)
    x = mc.sample(m, S, N_MC, gen)
    _check_moment_match_mc(model, m, S, x, mc)


def test_moment_match_monte_carlo_singular_cov(make_mgpr, mc):
    """Rank-deficient joint [x, u] with u = W x + b: finite, symmetric PSD, and matches MC."""
    model = make_mgpr(n=30, E=3, D=2, seed=10)
    gen = torch.Generator().manual_seed(11)
    mx = torch.tensor([0.2, -0.3], dtype=DT)
    A = torch.tensor([[0.4, 0.15], [0.15, 0.3]], dtype=DT)
    W = torch.tensor([[1.2, -0.7]], dtype=DT)
    b = torch.tensor([0.1], dtype=DT)
    m = torch.cat([mx, W @ mx + b])
    S = torch.cat([torch.cat([A, A @ W.T], 1), torch.cat([W @ A, W @ A @ W.T], 1)], 0)
    xs = mc.sample(mx, A, N_MC, gen)
    x = torch.cat([xs, xs @ W.T + b], 1)
    _, cov_f, cross = _check_moment_match_mc(model, m, S, x, mc)
    assert bool(torch.isfinite(cov_f).all()) and bool(torch.isfinite(cross).all())
    torch.testing.assert_close(cov_f, cov_f.T, rtol=0, atol=1e-14)
    assert float(torch.linalg.eigvalsh(cov_f).min()) >= 0.0
    # The joint covariance of [x̃, f] must be PSD too (it is a covariance).
    joint = torch.cat([torch.cat([S, cross], 1), torch.cat([cross.T, cov_f], 1)], 0)
    assert float(torch.linalg.eigvalsh(joint).min()) >= -1e-12


def test_moment_match_batched_matches_loop(make_mgpr, random_spd):
    model = make_mgpr(n=20, E=3, D=2, seed=12)
    gen = torch.Generator().manual_seed(13)
    means = torch.randn(3, 3, generator=gen, dtype=DT)
    covs = torch.stack([random_spd(3, gen, scale=s) for s in (0.1, 0.5, 1.5)])
    batched = model.moment_match(means, covs)
    assert [t.shape for t in batched] == [(3, 2), (3, 2, 2), (3, 3, 2)]
    for k in range(3):
        single = model.moment_match(means[k], covs[k])
        for got, want in zip(batched, single, strict=True):
            torch.testing.assert_close(
                got[k], want, rtol=1e-12, atol=1e-12 * float(want.abs().max())
            )
    # A shared mean broadcasts against a batch of covariances.
    shared = model.moment_match(means[0], covs)
    for k in range(3):
        single = model.moment_match(means[0], covs[k])
        for got, want in zip(shared, single, strict=True):
            torch.testing.assert_close(
                got[k], want, rtol=1e-12, atol=1e-12 * float(want.abs().max())
            )


def test_moment_match_zero_cov_reproduces_predict(make_mgpr):
    model = make_mgpr(n=20, E=3, D=2, seed=14)
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(15), dtype=DT)
    mean_f, cov_f, cross = model.moment_match(x, torch.zeros(4, 3, 3, dtype=DT))
    mu, var = model.predict(x)
    torch.testing.assert_close(mean_f, mu, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(cov_f.diagonal(dim1=-2, dim2=-1), var, rtol=1e-7, atol=1e-10)
    off = cov_f - torch.diag_embed(cov_f.diagonal(dim1=-2, dim2=-1))
    torch.testing.assert_close(off, torch.zeros_like(off), rtol=0, atol=1e-10)
    torch.testing.assert_close(cross, torch.zeros_like(cross), rtol=0, atol=0)


def test_moment_match_gradcheck_full_rank(make_mgpr):
    model = make_mgpr(n=6, E=2, D=2, seed=16)
    gen = torch.Generator().manual_seed(17)
    m = (0.3 * torch.randn(2, generator=gen, dtype=DT)).requires_grad_(True)
    L = (0.5 * torch.randn(2, 2, generator=gen, dtype=DT)).requires_grad_(True)

    def fn(mean, chol):
        return model.moment_match(mean, chol @ chol.T + 0.05 * torch.eye(2, dtype=DT))

    assert torch.autograd.gradcheck(fn, (m, L))


def test_moment_match_gradcheck_singular(make_mgpr):
    """Rank-one covariance ``a aᵀ`` (perturbations of ``a`` keep it PSD and singular)."""
    model = make_mgpr(n=6, E=2, D=2, seed=18)
    m = torch.tensor([0.1, -0.2], dtype=DT, requires_grad=True)
    a = torch.tensor([0.6, -0.4], dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda mean, v: model.moment_match(mean, torch.outer(v, v)), (m, a)
    )


def test_moment_match_is_translation_invariant(make_mgpr, random_spd):
    """The SE kernel depends on x - x' only: shifting data and input by c changes nothing."""
    model = make_mgpr(n=20, E=3, D=2, seed=30)
    m = torch.tensor([0.2, -0.1, 0.3], dtype=DT)
    S = random_spd(3, torch.Generator().manual_seed(31), scale=0.5)
    c = torch.tensor([10.0, -7.0, 3.0], dtype=DT)
    shifted = MGPR(
        model.X + c,
        model.Y,
        lengthscales=model.lengthscales.detach(),
        signal_variance=model.signal_variance.detach(),
        noise_variance=model.noise_variance.detach(),
    )
    for got, want in zip(shifted.moment_match(m + c, S), model.moment_match(m, S), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10 * float(want.abs().max()))


# ----------------------------------------------------------------------------- caching
def test_set_data_and_set_hyperparameters_invalidate_the_cache(make_mgpr):
    model = make_mgpr(n=15, E=2, D=2, seed=19)
    x = torch.randn(5, 2, generator=torch.Generator().manual_seed(20), dtype=DT)
    m, S = torch.zeros(2, dtype=DT), 0.3 * torch.eye(2, dtype=DT)
    model.predict(x)
    model.moment_match(m, S)  # fill the cache
    gen = torch.Generator().manual_seed(21)
    X2 = torch.randn(12, 2, generator=gen, dtype=DT)
    Y2 = torch.randn(12, 2, generator=gen, dtype=DT)
    model.set_data(X2, Y2)
    fresh = MGPR(
        X2,
        Y2,
        lengthscales=model.lengthscales.detach(),
        signal_variance=model.signal_variance.detach(),
        noise_variance=model.noise_variance.detach(),
    )
    torch.testing.assert_close(model.predict(x), fresh.predict(x), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(
        model.moment_match(m, S), fresh.moment_match(m, S), rtol=1e-13, atol=1e-14
    )
    model.set_hyperparameters(lengthscales=torch.tensor([0.7, 1.3], dtype=DT), noise_variance=0.05)
    fresh.set_hyperparameters(lengthscales=torch.tensor([0.7, 1.3], dtype=DT), noise_variance=0.05)
    fresh2 = MGPR(
        X2,
        Y2,
        lengthscales=torch.tensor([0.7, 1.3], dtype=DT),
        signal_variance=model.signal_variance.detach(),
        noise_variance=0.05,
    )
    torch.testing.assert_close(model.predict(x), fresh2.predict(x), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(
        model.moment_match(m, S), fresh2.moment_match(m, S), rtol=1e-13, atol=1e-14
    )


# ------------------------------------------------------------------------------- fitting
def test_fit_recovers_function_and_noise():
    gen = torch.Generator().manual_seed(22)
    n = 200
    X = 6.0 * torch.rand(n, 1, generator=gen, dtype=DT) - 3.0
    Y = torch.sin(2.0 * X) + 0.1 * torch.randn(n, 1, generator=gen, dtype=DT)
    model = MGPR(X, Y)
    result = model.fit(restarts=1)
    assert isinstance(result, FitResult)
    assert 0.6 * 0.01 <= float(result.noise_variance[0]) <= 1.6 * 0.01
    grid = torch.linspace(-2.8, 2.8, 101, dtype=DT)[:, None]
    mean, _ = model.predict(grid)
    err = mean - torch.sin(2.0 * grid)
    assert float(err.abs().max()) < 0.1  # below the noise std
    assert float(err.square().mean().sqrt()) < 0.05
    torch.testing.assert_close(
        result.log_marginal_likelihood,
        -_reference_objective(model, curb=False),
        rtol=1e-9,
        atol=1e-9,
    )


def _two_output_data(seed=0, n=40):
    gen = torch.Generator().manual_seed(seed)
    X = 6.0 * torch.rand(n, 1, generator=gen, dtype=DT) - 3.0
    Y = torch.cat([torch.sin(2.0 * X), torch.cos(X)], 1) + 0.05 * torch.randn(
        n, 2, generator=gen, dtype=DT
    )
    return X, Y


@pytest.mark.parametrize(
    ("init", "maxiter"),
    [((10.0, 1e-3, 1.0), 200), ((20.0, 1e-2, 1.0), 10)],
    ids=["all-noise-init", "short-runs"],
)
def test_fit_restarts_keep_the_best(init, maxiter):
    """A bad initialisation (long lengthscale, everything explained as noise) for restart 0."""
    X, Y = _two_output_data()
    ell, sf2, sn2 = init
    model = MGPR(
        X, Y, lengthscales=torch.tensor([ell], dtype=DT), signal_variance=sf2, noise_variance=sn2
    )
    alone = copy.deepcopy(model)
    result = model.fit(restarts=3, maxiter=maxiter, seed=1)
    alone_result = alone.fit(restarts=1, maxiter=maxiter)

    assert result.objective.shape == (3, 2)
    assert torch.equal(result.best_restart, result.objective.argmin(0))
    # This initialisation is bad enough that restart 0 is beaten for at least one output.
    assert bool((result.best_restart != 0).any())
    # Restart 0 starts from the current hyperparameters, so it reproduces a 1-restart fit.
    torch.testing.assert_close(
        result.objective[0], alone_result.objective[0], rtol=1e-10, atol=1e-10
    )
    # The kept parameters (chosen per output) reach the best objective of every output.
    best = result.objective.min(0).values
    torch.testing.assert_close(_reference_objective(model), best, rtol=1e-8, atol=1e-8)
    assert bool(
        (result.log_marginal_likelihood >= alone_result.log_marginal_likelihood - 1e-9).all()
    )
    torch.testing.assert_close(
        result.log_marginal_likelihood,
        model.log_marginal_likelihood().detach(),
        rtol=1e-12,
        atol=1e-12,
    )
    # The result's hyperparameters are those of the model, and copies of them.
    torch.testing.assert_close(result.lengthscales, model.lengthscales.detach(), rtol=0, atol=0)
    torch.testing.assert_close(
        result.signal_variance, model.signal_variance.detach(), rtol=0, atol=0
    )
    torch.testing.assert_close(result.noise_variance, model.noise_variance.detach(), rtol=0, atol=0)
    x = torch.linspace(-2.0, 2.0, 7, dtype=DT)[:, None]
    before = model.predict(x)
    kept = (
        model.lengthscales.detach().clone(),
        model.signal_variance.detach().clone(),
        model.noise_variance.detach().clone(),
    )
    result.lengthscales.mul_(3.0)
    result.signal_variance.add_(1.0)
    result.noise_variance.add_(1.0)
    for now, was in zip(
        (model.lengthscales, model.signal_variance, model.noise_variance), kept, strict=True
    ):
        torch.testing.assert_close(now.detach(), was, rtol=0, atol=0)
    torch.testing.assert_close(model.predict(x), before, rtol=0, atol=0)


def test_fit_survives_a_line_search_overflow():
    """Documented failure mode: L-BFGS tries a huge step (log lengthscale ~ -400, so 1/ℓ = inf).

    The data are benign (n = 40, y = sin 2x + noise) and the start is merely poor (ℓ = 30,
    σ²_f = 0.01, σ²_n = 0.5); the iterates before the bad trial point have a finite, improving
    objective. Expected: ``fit`` keeps the last finite parameters (as ``optimize_policy`` does)
    and returns a result at least as good as the start. Got: the whole restart is discarded and,
    with ``restarts=1``, ``NumericalError: every restart failed``.
    """
    X, Y = _two_output_data()
    model = MGPR(
        X,
        Y[:, :1],
        lengthscales=torch.tensor([30.0], dtype=DT),
        signal_variance=0.01,
        noise_variance=0.5,
    )
    start = _reference_objective(model)
    result = model.fit(restarts=1)
    assert bool(torch.isfinite(result.objective).all())
    assert bool((_reference_objective(model) <= start).all())


def test_fit_argument_checks(make_mgpr):
    model = make_mgpr(n=10, E=2, D=1)
    with pytest.raises(ValueError, match="restarts"):
        model.fit(restarts=0)
    with pytest.raises(ValueError, match="maxiter"):
        model.fit(maxiter=0)


# ---------------------------------------------------------------------------- bad input
def _data(n=10, E=2, D=2):
    gen = torch.Generator().manual_seed(23)
    return torch.randn(n, E, generator=gen, dtype=DT), torch.randn(n, D, generator=gen, dtype=DT)


def test_constructor_rejects_bad_data():
    X, Y = _data()
    with pytest.raises(ValueError, match=r"X: expected shape \(n, E\), got \(10,\)"):
        MGPR(X[:, 0], Y)
    with pytest.raises(ValueError, match=r"Y: expected shape \(n, D\), got \(10,\)"):
        MGPR(X, Y[:, 0])
    with pytest.raises(ValueError, match=r"X: expected shape \(n, E\), got \(1, 10, 2\)"):
        MGPR(X[None], Y)
    with pytest.raises(ValueError, match=r"X \(10, 2\) and Y \(9, 2\)"):
        MGPR(X, Y[:9])
    X_nan = X.clone()
    X_nan[3, 1] = math.nan
    with pytest.raises(
        ValueError, match=r"X: expected finite values, got 1 NaN/inf entries .*\(10, 2\)"
    ):
        MGPR(X_nan, Y)
    Y_inf = Y.clone()
    Y_inf[0, 0] = math.inf
    with pytest.raises(ValueError, match="Y: expected finite values"):
        MGPR(X, Y_inf)
    with pytest.raises(ValueError, match="expected n >= 1"):
        MGPR(X[:0], Y[:0])


def test_constructor_rejects_bad_hyperparameters():
    X, Y = _data()
    with pytest.raises(
        ValueError, match=r"lengthscales: expected shape \(2, 2\) or \(2,\), got \(3,\)"
    ):
        MGPR(X, Y, lengthscales=torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="lengthscales: expected all entries > 0"):
        MGPR(X, Y, lengthscales=torch.tensor([1.0, -1.0], dtype=DT))
    with pytest.raises(ValueError, match=r"signal_variance: expected shape \(2,\), got \(3,\)"):
        MGPR(X, Y, signal_variance=torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="signal_variance: expected finite"):
        MGPR(X, Y, signal_variance=torch.tensor([1.0, math.nan], dtype=DT))
    with pytest.raises(ValueError, match="noise_variance: expected values > noise_floor"):
        MGPR(X, Y, noise_variance=1e-7)
    with pytest.raises(ValueError, match="noise_floor"):
        MGPR(X, Y, noise_floor=-1.0)


def test_set_data_rejects_bad_data(make_mgpr):
    model = make_mgpr(n=10, E=3, D=2)
    gen = torch.Generator().manual_seed(24)
    with pytest.raises(ValueError, match=r"X \(8, 2\), Y \(8, 2\): expected \(n, 3\) and \(n, 2\)"):
        model.set_data(
            torch.randn(8, 2, generator=gen, dtype=DT), torch.randn(8, 2, generator=gen, dtype=DT)
        )
    with pytest.raises(ValueError, match=r"X \(8, 3\), Y \(8, 1\): expected \(n, 3\) and \(n, 2\)"):
        model.set_data(
            torch.randn(8, 3, generator=gen, dtype=DT), torch.randn(8, 1, generator=gen, dtype=DT)
        )
    Y = torch.randn(8, 2, generator=gen, dtype=DT)
    Y[1, 1] = math.nan
    with pytest.raises(ValueError, match="Y: expected finite values"):
        model.set_data(torch.randn(8, 3, generator=gen, dtype=DT), Y)
    assert model.num_data == 10  # unchanged after the rejected calls


def test_predict_rejects_bad_input(make_mgpr):
    model = make_mgpr(n=10, E=3, D=2)
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 3\) .*got \(4, 2\)"):
        model.predict(torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ValueError, match="x: expected finite values"):
        model.predict(torch.tensor([[0.0, math.inf, 0.0]], dtype=DT))


def test_moment_match_rejects_bad_input(make_mgpr):
    model = make_mgpr(n=10, E=3, D=2)
    m, S = torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT)
    with pytest.raises(ValueError, match=r"mean: expected shape \(\.\.\., 3\) .*got \(2,\)"):
        model.moment_match(torch.zeros(2, dtype=DT), S)
    with pytest.raises(ValueError, match=r"cov: expected shape \(\.\.\., 3, 3\) .*got \(2, 2\)"):
        model.moment_match(m, torch.eye(2, dtype=DT))
    with pytest.raises(ValueError, match="mean: expected finite values"):
        model.moment_match(torch.tensor([0.0, math.nan, 0.0], dtype=DT), S)
    with pytest.raises(ValueError, match="cov: expected finite values"):
        model.moment_match(m, torch.full((3, 3), math.inf, dtype=DT))
    with pytest.raises(
        ValueError, match=r"cov: covariance of shape \(3, 3\) is not positive semi-definite"
    ):
        model.moment_match(m, torch.diag(torch.tensor([1.0, -0.5, 1.0], dtype=DT)))
    asym = torch.eye(3, dtype=DT)
    asym[0, 1] = 0.5
    with pytest.raises(ValueError, match=r"cov: covariance of shape \(3, 3\) is not symmetric"):
        model.moment_match(m, asym)
    with pytest.raises(ValueError, match=r"mean \(2, 3\) and cov \(4, 3, 3\): batch dimensions"):
        model.moment_match(torch.zeros(2, 3, dtype=DT), torch.eye(3, dtype=DT).expand(4, 3, 3))


def test_moment_match_rejects_small_scale_indefinite_cov(make_mgpr):
    """check_covariance documents a relative PSD tolerance (eigenvalues down to -1e-8 max|eig|).

    For covariances with entries below 1 the code uses ``max(1, max|eig|)``, i.e. an absolute
    tolerance of 1e-8, so clearly indefinite small covariances are accepted.
    """
    model = make_mgpr(n=10, E=3, D=2)
    cov = torch.diag(torch.tensor([1e-6, 1e-6, -5e-9], dtype=DT))  # eigenvalue ratio -5e-3
    with pytest.raises(ValueError, match=r"cov: .*not positive semi-definite"):
        model.moment_match(torch.zeros(3, dtype=DT), cov)


def test_moment_match_far_from_the_data_is_a_numerical_error_not_garbage():
    """Found by the slow property profile: data at the 1e-7 scale (lengthscales ~5e-7) and an
    input ~1e9 lengthscales away returned a variance of -3.8e22 (the true one is ~σ² = 1)."""
    from safe_pilco import NumericalError

    X = torch.tensor(
        [
            [1.2573022109339328e-07, -1.321048632913019e-07],
            [6.40422650443282e-07, 1.049001171530397e-07],
            [-5.356693731611109e-07, 3.615950549094847e-07],
        ],
        dtype=DT,
    )
    Y = torch.tensor([[1.240254054884112e-07], [7.729171340046706e-07], [-2.435700433248049e-07]])
    model = MGPR(X, Y.to(DT))
    mean = torch.tensor([-535.6693731611109, 361.59505490948476], dtype=DT)
    cov = torch.tensor(
        [[116629.89170070356, 33331.33289885346], [33331.33289885346, 310572.6028897599]], dtype=DT
    )
    with pytest.raises(NumericalError, match=r"lengthscales from the training inputs"):
        model.moment_match(mean, cov)
    # the same geometry scaled back to the data (1e-9 of the distance) is fine
    _, cov_f, _ = model.moment_match(mean * 1e-9, cov * 1e-18)
    assert 0.0 <= float(cov_f) <= 1.0 + 1e-9
