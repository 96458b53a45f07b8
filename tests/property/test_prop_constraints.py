"""Properties of safe_pilco.safety.constraints and .probability: violation probabilities are
probabilities, bounds are conservative, probabilities are monotone in the size of the unsafe set,
bad input is named."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _props import (
    assert_named_error,
    assert_probability,
    gaussians,
)
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco.safety.constraints import BoxConstraint, EllipsoidObstacle, HalfspaceConstraint
from safe_pilco.safety.probability import (
    bivariate_normal_cdf,
    mvn_rectangle_probability,
    quadratic_form_cdf,
)

NAMES = ("mean", "cov")
#: Accuracy of the exact methods that are not closed forms (bivariate normal CDF ~1e-15,
#: ellipsoid quadrature ~1e-6, Genz QMC for K = 3 ~1e-4).
EXACT_TOL = {1: 1e-12, 2: 1e-6, 3: 2e-4}


def _probability_or_named_error(fn, case):
    try:
        p = fn(case.mean, case.cov)
    except Exception as exc:  # the property is about which exceptions
        assert not case.valid, f"{case.description}: valid input raised {exc!r}"
        assert_named_error(exc, NAMES)
        return None
    assert case.valid, f"{case.description}: invalid input accepted, got {p}"
    assert p.shape == torch.broadcast_shapes(case.mean.shape[:-1], case.cov.shape[:-2])
    assert_probability(p)
    return p


@given(case=gaussians(), seed=st.integers(0, 2**16), shift=st.floats(0.0, 5.0))
def test_halfspace_probability_and_monotone_in_offset(case, seed, shift):
    D = case.mean.shape[-1]
    a = np.random.default_rng(seed).standard_normal(D)
    a[0] = a[0] if a[0] != 0 else 1.0
    scale = float(case.mean.abs().max()) if bool(torch.isfinite(case.mean).all()) else 1.0
    b = float(np.random.default_rng(seed + 1).standard_normal()) * max(scale, 1.0)
    low = _probability_or_named_error(HalfspaceConstraint(a, b).violation_probability, case)
    if low is None:
        return
    # a larger offset b is a larger safe set: the violation probability cannot grow
    high = HalfspaceConstraint(a, b + shift * max(scale, 1.0)).violation_probability(
        case.mean, case.cov
    )
    assert bool((high <= low + 1e-12).all())


@given(
    case=gaussians(),
    seed=st.integers(0, 2**16),
    safe_inside=st.booleans(),
    widen=st.floats(0.0, 3.0),
)
def test_box_probability_bound_and_monotone_in_size(case, seed, safe_inside, widen):
    D = case.mean.shape[-1]
    rng = np.random.default_rng(seed)
    K = int(rng.integers(1, D + 1))
    dims = sorted(rng.choice(D, size=K, replace=False).tolist())
    scale = float(case.cov.diagonal(dim1=-2, dim2=-1).abs().max().sqrt()) if case.valid else 1.0
    centre = rng.standard_normal(K) * max(scale, 1e-3)
    half = rng.uniform(0.1, 2.0, K) * max(scale, 1e-3)
    box = BoxConstraint(centre - half, centre + half, dims, safe_inside=safe_inside)
    exact = _probability_or_named_error(box.violation_probability, case)
    if exact is None:
        return
    bound = box.violation_probability(case.mean, case.cov, method="bound")
    assert_probability(bound)
    assert bool((bound >= exact - EXACT_TOL[K]).all()), f"bound {bound} < exact {exact}"
    bigger = BoxConstraint(
        centre - half * (1 + widen), centre + half * (1 + widen), dims, safe_inside=safe_inside
    ).violation_probability(case.mean, case.cov)
    # a bigger safe box (safe_inside) is safer; a bigger keep-out box is less safe
    if safe_inside:
        assert bool((bigger <= exact + EXACT_TOL[K]).all())
    else:
        assert bool((bigger >= exact - EXACT_TOL[K]).all())


@given(case=gaussians(max_dim=3), seed=st.integers(0, 2**16), grow=st.floats(0.0, 2.0))
def test_ellipsoid_probability_bound_and_monotone_in_radius(case, seed, grow):
    D = case.mean.shape[-1]
    rng = np.random.default_rng(seed)
    K = int(rng.integers(1, min(D, 2) + 1))
    dims = sorted(rng.choice(D, size=K, replace=False).tolist())
    scale = float(case.cov.diagonal(dim1=-2, dim2=-1).abs().max().sqrt()) if case.valid else 1.0
    centre = rng.standard_normal(K) * max(scale, 1e-3)
    radius = float(rng.uniform(0.2, 2.0)) * max(scale, 1e-3)
    obstacle = EllipsoidObstacle.circle(centre.tolist(), radius, dims)
    exact = _probability_or_named_error(obstacle.violation_probability, case)
    if exact is None:
        return
    bound = obstacle.violation_probability(case.mean, case.cov, method="bound")
    assert_probability(bound)
    assert bool((bound >= exact - EXACT_TOL[2]).all())
    bigger = EllipsoidObstacle.circle(centre.tolist(), radius * (1 + grow), dims)
    assert bool((bigger.violation_probability(case.mean, case.cov) >= exact - EXACT_TOL[2]).all())


@given(case=gaussians(), seed=st.integers(0, 2**16))
def test_rectangle_and_quadratic_form_probabilities(case, seed):
    rng = np.random.default_rng(seed)
    D = case.mean.shape[-1]
    low = rng.standard_normal(D) * 2
    high = low + rng.uniform(0.0, 3.0, D)
    _probability_or_named_error(lambda m, S: mvn_rectangle_probability(m, S, low, high), case)
    if D <= 3:
        t = float(rng.uniform(0.1, 4.0))
        _probability_or_named_error(lambda m, S: quadratic_form_cdf(m, S, threshold=t), case)


@given(
    h=st.floats(-40, 40) | st.sampled_from([float("inf"), float("-inf")]),
    k=st.floats(-40, 40),
    rho=st.floats(-1.0, 1.0),
    dh=st.floats(0.0, 5.0),
)
def test_bivariate_normal_cdf_is_a_monotone_probability(h, k, rho, dh):
    p = bivariate_normal_cdf(h, k, rho)
    assert_probability(p)
    assert float(bivariate_normal_cdf(h + dh, k, rho)) >= float(p) - 1e-14
    assert float(bivariate_normal_cdf(h, k + dh, rho)) >= float(p) - 1e-14


@pytest.mark.parametrize("bad", [float("nan"), 1.5, -1.01])
def test_bivariate_normal_cdf_rejects_bad_correlation(bad):
    with pytest.raises(ValueError, match="rho"):
        bivariate_normal_cdf(0.0, 0.0, bad)
