"""Shared test helpers: seeded Monte-Carlo comparisons, random SPD matrices and toy GP models.

The helpers are exposed as fixtures (the test folders are not packages, so they cannot import a
helper module). Monte-Carlo tolerances are ``K_SE`` standard errors computed from the samples.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import pytest
import torch

from safe_pilco import MGPR

DT = torch.float64

#: Number of Monte-Carlo standard errors allowed (seeded, so a pass/fail is deterministic).
K_SE = 5.0


def _assert_mc_mean(samples: torch.Tensor, expected: torch.Tensor, *, k: float = K_SE) -> None:
    """``samples: (N, *shape)``; ``expected: shape``. ``|mean - expected| <= k * std / sqrt(N)``."""
    N = samples.shape[0]
    est = samples.mean(0)
    se = samples.std(0) / math.sqrt(N)
    err = (est - expected).abs()
    bound = k * se + 1e-12
    assert bool((err <= bound).all()), (
        f"MC mean mismatch:\n  estimate {est}\n  expected {expected}\n  |err| {err}\n"
        f"  bound {bound}"
    )


def _assert_mc_cov(
    a: torch.Tensor,
    b: torch.Tensor,
    expected: torch.Tensor,
    *,
    extra: torch.Tensor | None = None,
    k: float = K_SE,
) -> None:
    """Check ``Cov[a, b] (+ E[extra])`` against ``expected: (p, q)``; ``a: (N, p)``, ``b: (N, q)``.

    The per-sample statistic is the centred product ``(a_i - ā)(b_j - b̄)`` (plus ``extra: (N, p,
    q)`` if given, e.g. a conditional variance); the tolerance is ``k`` times its standard deviation
    over ``sqrt(N)``.
    """
    N = a.shape[0]
    prod = (a - a.mean(0))[:, :, None] * (b - b.mean(0))[:, None, :]
    if extra is not None:
        prod = prod + extra
    est = prod.mean(0)  # the 1/N bias (Cov/N) is far below the standard error
    se = prod.std(0) / math.sqrt(N)
    err = (est - expected).abs()
    bound = k * se + 1e-12
    assert bool((err <= bound).all()), (
        f"MC covariance mismatch:\n  estimate {est}\n  expected {expected}\n  |err| {err}\n"
        f"  bound {bound}"
    )


def _random_spd(
    dim: int, gen: torch.Generator, scale: float = 1.0, floor: float = 0.05
) -> torch.Tensor:
    A = torch.randn(dim, dim, generator=gen, dtype=DT)
    return scale * (A @ A.T / dim + floor * torch.eye(dim, dtype=DT))


def _sample_gaussian(
    mean: torch.Tensor, cov: torch.Tensor, N: int, gen: torch.Generator
) -> torch.Tensor:
    """``(N, d)`` samples of ``N(mean, cov)``; works for singular ``cov`` (eigen-root)."""
    eigval, eigvec = torch.linalg.eigh(cov)
    root = eigvec * eigval.clamp_min(0.0).sqrt()
    z = torch.randn(N, mean.shape[-1], generator=gen, dtype=mean.dtype)
    return mean + z @ root.T


def _make_mgpr(n: int = 30, E: int = 3, D: int = 2, seed: int = 0, noise: float = 0.01) -> MGPR:
    """A GP on smooth random data with fixed, distinct hyperparameters per output."""
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(n, E, generator=gen, dtype=DT)
    proj = torch.randn(E, D, generator=gen, dtype=DT)
    Y = torch.sin(X @ proj) + 0.1 * torch.randn(n, D, generator=gen, dtype=DT)
    ell = 0.8 + torch.rand(D, E, generator=gen, dtype=DT)
    sf2 = 0.5 + torch.rand(D, generator=gen, dtype=DT)
    sn2 = noise * (1.0 + torch.rand(D, generator=gen, dtype=DT))
    return MGPR(X, Y, lengthscales=ell, signal_variance=sf2, noise_variance=sn2)


@pytest.fixture
def mc() -> SimpleNamespace:
    """Monte-Carlo assertion helpers: ``mc.assert_mean``, ``mc.assert_cov``, ``mc.sample``."""
    return SimpleNamespace(
        assert_mean=_assert_mc_mean, assert_cov=_assert_mc_cov, sample=_sample_gaussian
    )


@pytest.fixture
def random_spd():
    """``random_spd(dim, gen, scale=1.0, floor=0.05)``: a random SPD matrix."""
    return _random_spd


@pytest.fixture
def make_mgpr():
    """``make_mgpr(n=30, E=3, D=2, seed=0, noise=0.01)``: a GP with fixed hyperparameters."""
    return _make_mgpr


@pytest.fixture
def gp0_reference():
    """Naive PILCO ``gp0`` (:func:`safe_pilco.moments.reference.gp0`)."""
    from safe_pilco.moments.reference import gp0

    return gp0


@pytest.fixture(scope="session")
def fused_kernel():
    """The compiled C++ kernel module (built on first use, cached on disk).

    Where it cannot be built the test is skipped with the reason, unless
    ``SAFE_PILCO_REQUIRE_FUSED=1`` (set by ``.ci/run``): then it fails, so that a broken build
    cannot pass CI by skipping every test of the kernel.
    """
    from safe_pilco.moments import fused

    module = fused.load_fused()
    if module is None:
        reason = f"fused kernel unavailable on this machine: {fused.unavailable_reason()}"
        if os.environ.get("SAFE_PILCO_REQUIRE_FUSED", "") == "1":
            pytest.fail(reason + " (SAFE_PILCO_REQUIRE_FUSED=1)")
        pytest.skip(reason)
    return module


@pytest.fixture
def single_thread():
    """Run a test with one intra-op thread.

    On a small (2-core) shared machine the many tiny tensor ops of the GP/PILCO code are up to
    ~50x slower with two intra-op threads as soon as another process competes for the cores
    (thread hand-offs stall). The result does not depend on it; only the run time does.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture
def obstacle_navigation_gp():
    """``(env, model, obstacle)``: ``ObstacleNavigation-v0``, an exact GP fitted (one thread) on
    three seeded random 40-step episodes, and the environment's default obstacle (radius 0.8 m
    at (2, 2)). Used by the filter and MPC tests."""
    import gymnasium as gym
    import numpy as np
    import safe_pilco_envs  # noqa: F401

    from safe_pilco.experiment.rollout import random_policy, rollout, training_pairs
    from safe_pilco.policy.features import StateFeatures
    from safe_pilco.safety.constraints import EllipsoidObstacle
    from safe_pilco.transforms import StateNormalizer

    torch.set_num_threads(1)
    env = gym.make("SafePilco/ObstacleNavigation-v0")
    episodes = [
        rollout(env, random_policy(env.action_space, np.random.default_rng(i)), 40, seed=i)
        for i in range(3)
    ]
    X, Y = training_pairs(episodes, StateNormalizer.identity(4), StateFeatures(4))
    model = MGPR(X, Y)
    model.fit(restarts=1, maxiter=50, seed=0)
    yield env, model, EllipsoidObstacle.circle([2.0, 2.0], 0.8, [0, 1])
    env.close()


@pytest.fixture(scope="module")
def double_integrator_gp() -> MGPR:
    """An exact GP fitted (one thread) to 120 seeded random transitions of a 2-D double
    integrator: state ``(px, py, vx, vy)``, action ``(ax, ay)``, one decision ``0.2 s``. Used by
    the safety-filter and step-model tests."""
    import numpy as np

    torch.set_num_threads(1)
    dt, n = 0.2, 120
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, size=(n, 4))
    u = rng.uniform(-1, 1, size=(n, 2))
    dx = np.concatenate([dt * x[:, 2:] + 0.5 * dt**2 * u, dt * u], axis=1)
    X = torch.as_tensor(np.concatenate([x, u], axis=1))
    Y = torch.as_tensor(dx + 1e-4 * rng.standard_normal(dx.shape))
    model = MGPR(X, Y)
    model.fit(restarts=1, maxiter=60, seed=0)
    return model
