"""Sampled verification: GP function samples against the exact posterior, whole trajectories
against exact sequential conditioning, and the Clopper–Pearson bound against scipy."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import binomtest

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
from safe_pilco.safety.constraints import HalfspaceConstraint
from safe_pilco.safety.sampling import (
    GPFunctionSamples,
    clopper_pearson_upper,
    sample_trajectories,
    sampled_risk,
)

F64 = torch.float64
K_SE = 5.0  # standard errors allowed (seeded draws: a pass or a failure is deterministic)


@pytest.mark.parametrize(("k", "n"), [(0, 10), (0, 1000), (3, 1000), (57, 200), (9, 10)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_clopper_pearson_upper_bound_equals_scipys_exact_interval(
    k: int, n: int, confidence: float
) -> None:
    want = binomtest(k, n, alternative="less").proportion_ci(confidence, method="exact").high
    assert clopper_pearson_upper(k, n, confidence) == pytest.approx(want, rel=1e-10, abs=1e-14)
    assert clopper_pearson_upper(n, n, confidence) == 1.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((1, 0), "samples"),
        ((-1, 5), "violations"),
        ((6, 5), "violations"),
        ((1, 5, 1.0), "confidence"),
    ],
)
def test_clopper_pearson_rejects_bad_arguments(args: tuple, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        clopper_pearson_upper(*args)


def _gp(n: int = 12, seed: int = 0) -> MGPR:
    """A 2-output GP on 2-D inputs with fixed hyperparameters."""
    g = torch.Generator().manual_seed(seed)
    X = 2 * torch.rand(n, 2, generator=g, dtype=F64) - 1
    Y = torch.stack([torch.sin(2 * X[:, 0]) * X[:, 1], torch.cos(X.sum(-1))], dim=-1)
    return MGPR(
        X,
        Y,
        lengthscales=torch.tensor([[0.6, 0.9], [1.2, 0.5]], dtype=F64),
        signal_variance=torch.tensor([0.8, 0.3], dtype=F64),
        noise_variance=torch.tensor([1e-3, 5e-3], dtype=F64),
    )


def _exact_posterior(gp: MGPR, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior mean ``(D, m)`` and covariance ``(D, m, m)`` at ``x: (m, E)``, written out."""
    X, Y = gp.X.detach(), gp.Y.detach()
    ell, sf2 = gp.lengthscales.detach(), gp.signal_variance.detach()
    sn2 = gp.noise_variance.detach()
    means, covs = [], []
    for a in range(Y.shape[1]):

        def k(p: torch.Tensor, q: torch.Tensor, a: int = a) -> torch.Tensor:
            d = (p[:, None, :] - q[None, :, :]) / ell[a]
            return sf2[a] * torch.exp(-0.5 * d.square().sum(-1))

        inv = torch.linalg.inv(k(X, X) + sn2[a] * torch.eye(X.shape[0], dtype=F64))
        means.append(k(x, X) @ inv @ Y[:, a])
        covs.append(k(x, x) - k(x, X) @ inv @ k(X, x))
    return torch.stack(means), torch.stack(covs)


def test_function_samples_have_the_exact_posterior_mean_and_covariance_at_two_points() -> None:
    """Values of the same function at two inputs: their mean, variances and covariance (which
    independent per-point draws would miss) match the exact posterior within standard errors."""
    gp = _gp()
    x = torch.tensor([[1.6, 1.4], [1.9, 1.2]], dtype=F64)  # beyond the data: wide, correlated
    S = 8000
    f = GPFunctionSamples(gp, S, 256, generator=torch.Generator().manual_seed(1))
    values = torch.stack([f(x[i].expand(S, 2)) for i in range(2)], dim=-1)  # (S, D, 2)
    mean, cov = _exact_posterior(gp, x)
    err = values.mean(0) - mean
    assert bool((err.abs() <= K_SE * values.std(0) / math.sqrt(S)).all()), err
    centred = values - values.mean(0)
    products = centred[..., :, None] * centred[..., None, :]  # (S, D, 2, 2)
    err = products.mean(0) - cov
    bound = K_SE * products.std(0) / math.sqrt(S) + 1e-12
    assert bool((err.abs() <= bound).all()), (err, bound)
    assert bool((cov[:, 0, 1].abs() > 10 * bound[:, 0, 1]).all())  # the covariance is not ~0


def test_a_sparse_gp_is_refused() -> None:
    from safe_pilco import SparseMGPR

    gp = _gp()
    sparse = SparseMGPR(gp.X, gp.Y, num_inducing=4)
    with pytest.raises(ValueError, match="SparseMGPR"):
        GPFunctionSamples(sparse, 10)


def _problem(horizon: int) -> PILCO:
    """A 1-D system ``x' = x + f(x, u)`` with a linear controller, learned from 10 points."""
    g = torch.Generator().manual_seed(3)
    x = 2 * torch.rand(10, 1, generator=g, dtype=F64) - 1
    u = 2 * torch.rand(10, 1, generator=g, dtype=F64) - 1
    delta = 0.3 * torch.sin(2 * x) + 0.2 * u
    gp = MGPR(
        torch.cat([x, u], -1),
        delta,
        lengthscales=torch.tensor([[0.7, 1.5]], dtype=F64),
        signal_variance=torch.tensor([0.05], dtype=F64),
        noise_variance=torch.tensor([1e-4], dtype=F64),
    )
    controller = LinearController(1, 1, 1.0, "sin", generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        controller.weight.fill_(-1.2)
        controller.bias.fill_(0.1)
    cost = SaturatingCost(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64))
    m0 = torch.tensor([0.4], dtype=F64)
    s0 = torch.tensor([[0.04]], dtype=F64)
    return PILCO(gp, controller, cost, horizon, m0, s0)


def _exact_sequential_trajectories(pilco: PILCO, S: int, seed: int) -> torch.Tensor:
    """The oracle: each trajectory conditions the exact GP posterior on its own earlier
    function values (joint Gaussian over the visited inputs), one sample at a time."""
    gp = pilco.model
    X, Y = gp.X.detach(), gp.Y.detach()[:, 0]
    ell, sf2 = gp.lengthscales.detach()[0], gp.signal_variance.detach()[0]
    sn2 = gp.noise_variance.detach()[0]

    def k(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        d = (p[:, None, :] - q[None, :, :]) / ell
        return sf2 * torch.exp(-0.5 * d.square().sum(-1))

    inv = torch.linalg.inv(k(X, X) + sn2 * torch.eye(X.shape[0], dtype=F64))
    g = torch.Generator().manual_seed(seed)
    out = torch.empty(S, pilco.horizon + 1, 1, dtype=F64)
    with torch.no_grad():
        for s in range(S):
            z = pilco.initial_mean + pilco.initial_cov.sqrt() @ torch.randn(
                1, generator=g, dtype=F64
            )
            seen, values = [], []
            out[s, 0] = z
            for t in range(pilco.horizon):
                inp = torch.cat([z, pilco.controller(z)])[None]
                P = torch.cat([*seen, inp]) if seen else inp
                mean = k(P, X) @ inv @ Y
                cov = k(P, P) - k(P, X) @ inv @ k(X, P)
                m_new, c_new = mean[-1], cov[-1, -1]
                if seen:
                    c_pp = cov[:-1, :-1] + 1e-12 * torch.eye(len(seen), dtype=F64)
                    gain = torch.linalg.solve(c_pp, cov[:-1, -1])
                    m_new = m_new + gain @ (torch.stack(values) - mean[:-1])
                    c_new = c_new - gain @ cov[:-1, -1]
                f = m_new + c_new.clamp_min(0).sqrt() * torch.randn((), generator=g, dtype=F64)
                seen.append(inp)
                values.append(f)
                z = z + f
                out[s, t + 1] = z
    return out


def test_the_first_step_matches_moment_matching_exactly() -> None:
    """From a Gaussian initial state, one step's mean and variance are what moment matching
    computes exactly; the sampled first states must agree within standard errors."""
    pilco = _problem(horizon=1)
    S = 8000
    paths = sample_trajectories(pilco, S, features=256, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        means, covs = pilco.propagate()
    x1 = paths[:, 1, 0]
    assert abs(float(x1.mean() - means[1, 0])) <= K_SE * float(x1.std()) / math.sqrt(S)
    sq = (x1 - x1.mean()) ** 2
    assert abs(float(sq.mean() - covs[1, 0, 0])) <= K_SE * float(sq.std()) / math.sqrt(S)


def test_whole_trajectories_match_exact_sequential_conditioning() -> None:
    """Means and covariances of whole trajectories (all steps jointly) from the pathwise sampler
    and from the exact sequential oracle agree within two-sample standard errors."""
    pilco = _problem(horizon=3)
    S = 3000
    fast = sample_trajectories(pilco, S, features=256, generator=torch.Generator().manual_seed(4))
    slow = _exact_sequential_trajectories(pilco, S, seed=5)
    a, b = fast[:, 1:, 0], slow[:, 1:, 0]  # (S, T)
    err = a.mean(0) - b.mean(0)
    se = (a.var(0) / S + b.var(0) / S).sqrt()
    assert bool((err.abs() <= K_SE * se).all()), (err, se)
    pa = (a - a.mean(0))[:, :, None] * (a - a.mean(0))[:, None, :]
    pb = (b - b.mean(0))[:, :, None] * (b - b.mean(0))[:, None, :]
    err = pa.mean(0) - pb.mean(0)
    se = (pa.var(0) / S + pb.var(0) / S).sqrt()
    assert bool((err.abs() <= K_SE * se).all()), (err, se)


def test_sampled_risk_counts_trajectories_that_ever_violate() -> None:
    pilco = _problem(horizon=4)
    paths = sample_trajectories(pilco, 4000, generator=torch.Generator().manual_seed(6))
    limit = float(paths[:, 1:, 0].quantile(0.9))
    risk = sampled_risk(paths, [HalfspaceConstraint([1.0], limit)], confidence=0.95)
    ever = (paths[:, 1:, 0] > limit).any(-1)
    assert risk.violating == int(ever.sum()) and risk.samples == 4000
    assert risk.estimate == pytest.approx(float(ever.double().mean()))
    assert risk.upper_bound == clopper_pearson_upper(risk.violating, 4000, 0.95)
    assert risk.per_step.shape == (4,)
    assert 0.0 < risk.estimate < risk.upper_bound < 1.0
