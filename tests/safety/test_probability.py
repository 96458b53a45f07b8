"""Tests of safe_pilco.safety.probability: the Gaussian probabilities against scipy (bivariate
normal CDF, box probabilities, quadratic forms), their limits, gradients and input validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _gaussians import spd as _spd
from scipy.stats import multivariate_normal, ncx2, norm

from safe_pilco.safety.constraints import EllipsoidObstacle
from safe_pilco.safety.probability import (
    bivariate_normal_cdf,
    mvn_rectangle_probability,
    quadratic_form_cdf,
)

F64 = torch.float64
INF = math.inf

# stated accuracies (absolute), as in test_constraints.py
ACC_QMC = 1e-4  # box, K >= 3
ACC_ELLIPSOID = 1e-5  # nested quadrature, K <= 4


# ------------------------------------------------------------------------------------------------
# reference values from scipy
# ------------------------------------------------------------------------------------------------

BVN_POINTS = [
    (0.3, -0.2, 0.999),
    (0.5, 0.5, 0.999),
    (-1.0, -1.2, 0.999),
    (1.0, 1.0, -0.95),
    (2.0, -1.0, -0.95),
    (-0.5, 0.7, -0.95),
    (0.1, 0.2, 0.0),
    (-1.0, 2.0, 0.5),
    (1.5, -0.3, -0.6),
    (-2.5, -2.4, 0.93),
    (0.7, 0.69, 0.9999),
    (0.0, 0.0, -0.999),
]


@pytest.mark.parametrize(("h", "k", "rho"), BVN_POINTS)
def test_bivariate_normal_cdf_matches_scipy(h: float, k: float, rho: float) -> None:
    ref = multivariate_normal.cdf(
        [h, k], mean=[0, 0], cov=[[1, rho], [rho, 1]], abseps=1e-12, releps=1e-12
    )
    assert float(bivariate_normal_cdf(h, k, rho)) == pytest.approx(ref, abs=1e-10)


def test_bivariate_normal_cdf_limits() -> None:
    k = torch.tensor([-1.0, 0.3, 2.0], dtype=F64)
    for rho in (-1.0, -0.99, 0.0, 0.5, 0.95, 1.0):
        assert torch.allclose(bivariate_normal_cdf(INF, k, rho), torch.special.ndtr(k), atol=1e-15)
        assert torch.allclose(bivariate_normal_cdf(k, INF, rho), torch.special.ndtr(k), atol=1e-15)
        assert torch.all(bivariate_normal_cdf(-INF, k, rho) == 0)
    h = torch.tensor([0.2], dtype=F64)
    assert float(bivariate_normal_cdf(h, 0.5, 1.0)) == pytest.approx(norm.cdf(0.2), abs=1e-15)
    assert float(bivariate_normal_cdf(h, 0.5, -1.0)) == pytest.approx(
        norm.cdf(0.2) - norm.cdf(-0.5), abs=1e-15
    )
    # continuity across the branch switch at |rho| = 0.925 and towards |rho| = 1
    rhos = torch.tensor([0.925 - 1e-9, 0.925, 1 - 1e-12, 1.0], dtype=F64)
    vals = bivariate_normal_cdf(0.4, 0.1, rhos)
    assert abs(float(vals[0] - vals[1])) < 1e-9
    assert abs(float(vals[2] - vals[3])) < 1e-6


def test_bivariate_normal_cdf_gradcheck() -> None:
    h = torch.tensor([0.3, -1.0, 0.5, 1.2], dtype=F64, requires_grad=True)
    k = torch.tensor([-0.2, 0.4, 0.45, 1.0], dtype=F64, requires_grad=True)
    rho = torch.tensor([0.3, -0.95, 0.97, -0.6], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(bivariate_normal_cdf, (h, k, rho))


def test_rectangle_probability_matches_scipy() -> None:
    mean = np.array([0.2, -0.4])
    cov = np.array([[1.0, -0.7], [-0.7, 0.5]])
    low, high = np.array([-1.0, -1.5]), np.array([0.8, 0.1])
    ref = multivariate_normal.cdf(high, mean=mean, cov=cov, lower_limit=low, abseps=1e-11)
    p = mvn_rectangle_probability(mean, cov, low, high)
    assert float(p) == pytest.approx(ref, abs=1e-9)
    mean3 = np.array([0.2, -0.4, 0.1])
    cov3 = _spd(3, 7).numpy()
    low3, high3 = np.array([-1.0, -1.5, -0.5]), np.array([0.8, 0.1, 2.0])
    ref3 = multivariate_normal.cdf(high3, mean=mean3, cov=cov3, lower_limit=low3, abseps=1e-9)
    p3 = mvn_rectangle_probability(mean3, cov3, low3, high3)
    assert float(p3) == pytest.approx(ref3, abs=ACC_QMC)


@pytest.mark.parametrize("K", [1, 2, 3, 4, 5])
def test_quadratic_form_cdf_matches_noncentral_chi2(K: int) -> None:
    """Isotropic covariance sigma^2 I and the ball of radius r: |x|^2 / sigma^2 is noncentral
    chi-square with K degrees of freedom and noncentrality |m|^2 / sigma^2."""
    sigma, r = 0.4, 1.1
    for m0 in (0.0, 0.7, 1.5, 2.0):
        mean = torch.full((K,), m0 / math.sqrt(K), dtype=F64)
        cov = sigma**2 * torch.eye(K, dtype=F64)
        p = quadratic_form_cdf(mean, cov, threshold=r**2)
        ref = ncx2.cdf(r**2 / sigma**2, K, m0**2 / sigma**2)
        acc = ACC_ELLIPSOID if K <= 4 else 2 * ACC_QMC  # K >= 5: quasi-Monte Carlo
        assert float(p) == pytest.approx(ref, abs=acc), (K, m0)


def test_quadratic_form_cdf_shape_argument() -> None:
    A = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    mean = torch.tensor([0.3, -0.2], dtype=F64)
    cov = torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=F64)
    obstacle = EllipsoidObstacle([0.0, 0.0], A, dims=[0, 1])
    p1 = quadratic_form_cdf(mean, cov, A)
    p2 = obstacle.violation_probability(mean, cov)
    assert float(p1) == pytest.approx(float(p2), abs=1e-12)
    # threshold t: x^T A x < t  <=>  x^T (A / t) x < 1
    p3 = quadratic_form_cdf(mean, cov, A, threshold=2.5)
    p4 = quadratic_form_cdf(mean, cov, A / 2.5)
    assert float(p3) == pytest.approx(float(p4), abs=1e-12)


def test_ellipsoid_qmc_fallback_agrees_with_quadrature() -> None:
    mean = torch.tensor([0.4, -0.2, 0.3], dtype=F64)
    cov = 0.3 * _spd(3, 11)
    p_gl = quadratic_form_cdf(mean, cov)
    p_qmc = quadratic_form_cdf(mean, cov, n_nodes=0)
    assert float(p_qmc) == pytest.approx(float(p_gl), abs=ACC_QMC)


# ------------------------------------------------------------------------------------------------
# input validation
# ------------------------------------------------------------------------------------------------


def test_validation_errors() -> None:
    eye2 = torch.eye(2, dtype=F64)
    with pytest.raises(ValueError, match="rho"):
        bivariate_normal_cdf(0.0, 0.0, 1.5)
    with pytest.raises(ValueError, match="h"):
        bivariate_normal_cdf(math.nan, 0.0, 0.5)
    with pytest.raises(ValueError, match="threshold"):
        quadratic_form_cdf(torch.zeros(2), eye2, threshold=0.0)
    with pytest.raises(ValueError, match="low"):
        mvn_rectangle_probability(torch.zeros(2), eye2, torch.zeros(3), torch.ones(2))
