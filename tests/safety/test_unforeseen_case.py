"""A small case of the kind of cartpole-limited seed 0's episode 10 (docs/unforeseen-violation.md):
the GP is right, moment matching is confident, the GP's own sampled trajectories violate.

The system is one-dimensional, ``x' = x + g(x)`` with ``g(x) = -x/2 + w softplus((x - c)/w)``:
states below a threshold near ``x* ≈ 1`` are pulled to 0, states above it run away. From
``x_0 ~ N(0, 0.5²)`` a fraction ``≈ P(x_0 > x*) ≈ 2.5 %`` of the trajectories crosses the limit
``x <= 2.5``. Moment matching is exact for one step, but it re-fits a Gaussian at every step; the
bulk contracts, the Gaussian contracts with it and loses the escaping tail, so its risk is
~1e-11. Sampled trajectories of the same GP keep the tail. The expected sampled fraction is
derived independently: the GP's posterior mean map (``MGPR.predict``, no moment matching, no
sampling) iterated from a fine grid of initial states gives the set of initial states that
violate, and its Gaussian mass is a closed form.
"""

from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import beta, norm

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
from safe_pilco.safety.constraints import HalfspaceConstraint
from safe_pilco.safety.risk import RiskEstimator
from safe_pilco.safety.sampling import sample_trajectories, sampled_risk

F64 = torch.float64
C, W = 0.5, 0.2  # the kink of g and its width
S0 = 0.5  # initial std
LIMIT = 2.5  # x <= LIMIT is safe
T = 20
SAMPLES = 2000
K_SE = 4.0  # standard errors allowed (seeded draws: a pass or a failure is deterministic)


def _g(x: torch.Tensor) -> torch.Tensor:
    return -0.5 * x + W * torch.nn.functional.softplus((x - C) / W)


@pytest.fixture(scope="module")
def pilco() -> PILCO:
    """The GP on 60 noisy transitions over [-2.5, 4.5] (inputs ``[x, u]``, ``u`` unused by
    ``g``), fixed hyperparameters near their evidence optimum, a zero linear controller."""
    gen = torch.Generator().manual_seed(0)
    x = torch.linspace(-2.5, 4.5, 60, dtype=F64)[:, None]
    u = 0.2 * torch.rand(60, 1, generator=gen, dtype=F64) - 0.1
    y = _g(x) + 0.01 * torch.randn(60, 1, generator=gen, dtype=F64)
    gp = MGPR(
        torch.cat([x, u], -1),
        y,
        lengthscales=torch.tensor([[1.15, 5.0]], dtype=F64),
        signal_variance=torch.tensor([0.5], dtype=F64),
        noise_variance=torch.tensor([1e-4], dtype=F64),
    )
    zero = LinearController(
        1, 1, weight=torch.zeros(1, 1, dtype=F64), bias=torch.zeros(1, dtype=F64)
    )
    cost = SaturatingCost(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64))
    return PILCO(gp, zero, cost, T, torch.zeros(1, dtype=F64), torch.tensor([[S0**2]], dtype=F64))


def _escape_threshold(gp: MGPR) -> float:
    """The smallest initial state whose posterior-mean trajectory crosses the limit within
    ``T`` steps (the violating initial states form the interval above it)."""
    grid = torch.linspace(-3.0, 3.0, 3001, dtype=F64)[:, None]
    z, violates = grid.clone(), torch.zeros(grid.shape[0], dtype=torch.bool)
    with torch.no_grad():
        for _ in range(T):
            mean, _ = gp.predict(torch.cat([z, torch.zeros_like(z)], -1))
            z = z + mean
            violates |= z[:, 0] > LIMIT
    threshold = float(grid[violates, 0].min())
    assert bool(violates[grid[:, 0] >= threshold].all())  # one interval, as the map implies
    return threshold


def test_moment_matching_is_confident_where_the_gps_own_trajectories_violate(
    pilco: PILCO,
) -> None:
    estimator = RiskEstimator([HalfspaceConstraint([1.0], LIMIT)])
    with torch.no_grad():
        means, covs = pilco.propagate()
    mm_risk = float(estimator.trajectory_risk(means, covs).total)
    paths = sample_trajectories(pilco, SAMPLES, generator=torch.Generator().manual_seed(1))
    risk = sampled_risk(paths, [HalfspaceConstraint([1.0], LIMIT)])

    # the independent expectation: the Gaussian mass of the initial states that escape
    p = float(norm.sf(_escape_threshold(pilco.model) / S0))
    assert 0.01 < p < 0.05
    se = math.sqrt(p * (1 - p) / SAMPLES)
    assert abs(risk.estimate - p) <= K_SE * se, (risk.estimate, p, se)

    # moment matching calls the same policy on the same GP safe by ten orders of magnitude
    assert mm_risk < 1e-8
    lower = float(beta.ppf(0.05, risk.violating, SAMPLES - risk.violating + 1))
    assert lower > 1e6 * mm_risk
    assert risk.upper_bound >= risk.estimate

    # one step of moment matching is exact: mean and variance of x_1 agree with the samples
    x1 = paths[:, 1, 0]
    assert abs(float(x1.mean() - means[1, 0])) <= K_SE * float(x1.std()) / math.sqrt(SAMPLES)
    sq = (x1 - x1.mean()) ** 2
    assert abs(float(sq.mean() - covs[1, 0, 0])) <= K_SE * float(sq.std()) / math.sqrt(SAMPLES)
    # ... the collapse builds up over the steps: at T the samples are two orders wider
    assert float(paths[:, -1, 0].std()) > 100 * float(covs[-1, 0, 0].sqrt())


def test_the_gp_is_right_along_an_escaping_trajectory_and_foresees_it_from_its_start(
    pilco: PILCO,
) -> None:
    gp = pilco.model
    xs = [torch.tensor([1.3], dtype=F64)]
    while float(xs[-1]) < 4.0:  # inside the data
        xs.append(xs[-1] + _g(xs[-1]))
    x = torch.stack(xs)
    with torch.no_grad():
        mean, var = gp.predict(torch.cat([x[:-1], torch.zeros_like(x[:-1])], -1))
        z = ((x[1:] - x[:-1]) - mean) / (var + gp.noise_variance).sqrt()
    assert len(xs) >= 6
    assert float(z.abs().max()) < 3.0, z  # calibrated: no confident error

    point = PILCO(
        gp,
        pilco.controller,
        pilco.cost,
        T,
        x[0],
        torch.tensor([[1e-10]], dtype=F64),
    )
    estimator = RiskEstimator([HalfspaceConstraint([1.0], LIMIT)])
    with torch.no_grad():
        means, covs = point.propagate()
    assert float(estimator.trajectory_risk(means, covs).total) > 0.99
