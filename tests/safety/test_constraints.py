"""Tests of safe_pilco.safety.constraints: violation probabilities against Monte Carlo, bounds,
gradients, batching, degenerate covariances and input validation (the Gaussian numerics behind
them against scipy: test_probability.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _gaussians import spd as _spd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import ncx2, norm

from safe_pilco.safety.constraints import (
    BoxConstraint,
    Constraint,
    EllipsoidObstacle,
    HalfspaceConstraint,
)

F64 = torch.float64
N_MC = 200_000
INF = math.inf

# stated accuracies of the default methods (absolute)
ACC_EXACT = 1e-9  # closed forms and the bivariate normal CDF
ACC_QMC = 1e-4  # box, K >= 3
ACC_ELLIPSOID = 1e-5  # nested quadrature, K <= 4


def _mc_probability(constraint, mean: torch.Tensor, cov: torch.Tensor, seed: int = 0) -> float:
    """Monte Carlo estimate of P(violated) (works for singular covariances)."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(N_MC, mean.shape[-1], generator=g, dtype=F64)
    evals, evecs = torch.linalg.eigh(cov)
    x = mean + z @ (evecs * evals.clamp_min(0).sqrt()).T
    return float(constraint.violated(x).to(F64).mean())


def _mc_tol(p: float, acc: float) -> float:
    return 5.0 * math.sqrt(max(p * (1 - p), 1.0 / N_MC) / N_MC) + acc


# ------------------------------------------------------------------------------------------------
# cases shared by the Monte Carlo, bound and batching tests
# ------------------------------------------------------------------------------------------------

S3 = _spd(3, 1)
S4 = _spd(4, 2, corr=0.9)
S5 = _spd(5, 3, scale=0.7)

CASES = {
    # name: (constraint, mean, cov, stated accuracy of the default method)
    "halfspace": (
        HalfspaceConstraint([1.0, -2.0, 0.5], 0.7),
        torch.tensor([0.2, -0.3, 0.1], dtype=F64),
        S3,
        ACC_EXACT,
    ),
    "box1_inside": (
        BoxConstraint([-1.0], [0.8], dims=[1]),
        torch.tensor([0.0, 0.2, 0.0], dtype=F64),
        S3,
        ACC_EXACT,
    ),
    "box1_keepout": (
        BoxConstraint([-0.5], [INF], dims=[2], safe_inside=False),
        torch.tensor([0.0, 0.2, 0.3], dtype=F64),
        S3,
        ACC_EXACT,
    ),
    "box2_crossing": (
        BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 2], safe_inside=False),
        torch.tensor([0.4, 1.0, -0.5, 1.0], dtype=F64),
        S4,
        ACC_EXACT,
    ),
    "box2_inside_inf": (
        BoxConstraint([-INF, -0.5], [1.2, 2.0], dims=[3, 1]),
        torch.tensor([0.0, 0.3, 0.0, 0.5], dtype=F64),
        S4,
        ACC_EXACT,
    ),
    "box3_inside": (
        BoxConstraint([-2.0, -1.5, -INF], [1.5, 2.0, 1.0], dims=[0, 1, 3]),
        torch.tensor([0.3, -0.2, 0.0, 0.1], dtype=F64),
        S4,
        ACC_QMC,
    ),
    "box3_keepout": (
        BoxConstraint([-1.0, -1.0, -1.0], [1.0, 1.0, 1.5], dims=[0, 1, 2], safe_inside=False),
        torch.tensor([0.5, -0.2, 0.3, 0.0], dtype=F64),
        S4,
        ACC_QMC,
    ),
    "box4_inside": (
        BoxConstraint([-1.5, -2.0, -1.0, -INF], [2.0, 1.5, INF, 1.0], dims=[0, 1, 2, 4]),
        torch.tensor([0.1, 0.2, -0.1, 0.0, -0.2], dtype=F64),
        S5,
        ACC_QMC,
    ),
    "box4_keepout": (
        BoxConstraint([-1.0] * 4, [1.0, 1.0, 1.0, 2.0], dims=[4, 3, 2, 1], safe_inside=False),
        torch.tensor([0.1, 0.2, -0.1, 0.0, 0.3], dtype=F64),
        S5,
        ACC_QMC,
    ),
    "ellipsoid1": (
        EllipsoidObstacle([0.5], [[4.0]], dims=[1]),
        torch.tensor([0.0, 0.2, 0.0], dtype=F64),
        S3,
        ACC_EXACT,
    ),
    "ellipsoid2_circle": (
        EllipsoidObstacle.circle([2.0, 2.0], 0.8, dims=[0, 1]),
        torch.tensor([1.5, 1.2, 0.0, 0.0], dtype=F64),
        0.15 * S4,
        ACC_ELLIPSOID,
    ),
    "ellipsoid2_rotated": (
        EllipsoidObstacle([0.2, -0.1], [[2.0, 0.9], [0.9, 1.0]], dims=[2, 0]),
        torch.tensor([0.5, 0.0, -0.4, 0.0], dtype=F64),
        S4,
        ACC_ELLIPSOID,
    ),
    "ellipsoid2_near_edge": (
        EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 1]),
        torch.tensor([0.0, 0.98, 0.0], dtype=F64),
        0.0004 * S3,
        ACC_ELLIPSOID,
    ),
    "ellipsoid3": (
        EllipsoidObstacle([0.0, 0.3, 0.1], torch.diag(torch.tensor([1.0, 2.0, 0.5])), [0, 1, 3]),
        torch.tensor([0.4, -0.2, 0.0, 0.5], dtype=F64),
        0.5 * S4,
        ACC_ELLIPSOID,
    ),
    "ellipsoid4": (
        EllipsoidObstacle([0.0, 0.3, 0.1, 0.0], torch.eye(4) / 1.5, [0, 1, 3, 4]),
        torch.tensor([0.4, -0.2, 0.0, 0.5, 0.1], dtype=F64),
        0.5 * S5,
        ACC_ELLIPSOID,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_default_probability_matches_monte_carlo(name: str) -> None:
    constraint, mean, cov, acc = CASES[name]
    p = constraint.violation_probability(mean, cov)
    assert p.shape == () and p.dtype == F64
    mc = _mc_probability(constraint, mean, cov)
    assert 1e-3 < mc < 1 - 1e-3, f"uninformative case {name}: MC estimate {mc}"
    assert abs(float(p) - mc) <= _mc_tol(float(p), acc), (name, float(p), mc)


@pytest.mark.parametrize("name", list(CASES))
def test_bound_is_conservative(name: str) -> None:
    constraint, mean, cov, acc = CASES[name]
    bound = constraint.violation_probability(mean, cov, method="bound")
    exact = constraint.violation_probability(mean, cov)
    mc = _mc_probability(constraint, mean, cov)
    assert float(bound) <= 1.0
    assert float(bound) >= mc - _mc_tol(mc, 0.0)
    assert float(bound) >= float(exact) - acc


def test_bound_method_in_constructor() -> None:
    box = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 1], method="bound")
    mean = torch.tensor([0.5, 0.5], dtype=F64)
    cov = torch.tensor([[0.5, 0.2], [0.2, 0.4]], dtype=F64)
    p_bound = box.violation_probability(mean, cov)
    p_exact = box.violation_probability(mean, cov, method="exact")
    sd = cov.diagonal().sqrt()
    union = (norm.cdf((-1 - mean) / sd) + norm.sf((1 - mean) / sd)).sum()
    assert float(p_bound) == pytest.approx(float(union), abs=1e-12)
    assert float(p_bound) > float(p_exact)


def test_box_bound_uses_standard_deviation() -> None:
    """A regression guard: the union bound must scale by sqrt(S_kk), not by S_kk."""
    box = BoxConstraint([-1.0], [1.0], dims=[0])
    cov = torch.tensor([[0.25]], dtype=F64)
    p = box.violation_probability(torch.zeros(1, dtype=F64), cov, method="bound")
    assert float(p) == pytest.approx(2 * norm.sf(1 / 0.5), abs=1e-14)


def test_keepout_bound_is_min_of_marginals() -> None:
    box = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 1], safe_inside=False)
    mean = torch.tensor([0.3, 0.9], dtype=F64)
    cov = torch.tensor([[0.5, 0.3], [0.3, 0.4]], dtype=F64)
    p = box.violation_probability(mean, cov, method="bound")
    sd = cov.diagonal().sqrt().numpy()
    marg = norm.cdf((1 - mean.numpy()) / sd) - norm.cdf((-1 - mean.numpy()) / sd)
    assert float(p) == pytest.approx(marg.min(), abs=1e-14)


# ------------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------------

GRAD_CASES = [
    "halfspace",
    "box1_inside",
    "box1_keepout",
    "box2_crossing",
    "box2_inside_inf",
    "box3_keepout",
    "box4_inside",
    "ellipsoid1",
    "ellipsoid2_rotated",
    "ellipsoid2_circle",
    "ellipsoid3",
]


@pytest.mark.parametrize("method", ["exact", "bound"])
@pytest.mark.parametrize("name", GRAD_CASES)
def test_gradcheck_mean_and_cov(name: str, method: str) -> None:
    constraint, mean, cov, _ = CASES[name]
    D = mean.shape[-1]
    chol = torch.linalg.cholesky(cov).clone().requires_grad_(True)
    means = torch.stack([mean, mean + 0.15]).clone().requires_grad_(True)
    kwargs = {} if method == "exact" else {"method": "bound"}

    def f(m: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
        return constraint.violation_probability(m, L @ L.T, **kwargs)

    assert means.shape == (2, D)
    assert torch.autograd.gradcheck(f, (means, chol), atol=1e-6, rtol=1e-4)


def test_gradcheck_isotropic_ellipsoid() -> None:
    """Repeated eigenvalues (a circle under an isotropic covariance): the eigenframe is computed
    without gradient, so no eigenvector derivative (undefined here) is needed. More nodes than the
    default keep the frame-dependent quadrature error (~1e-10, the frame jumps under finite
    differences) below gradcheck's resolution."""
    obstacle = EllipsoidObstacle.circle([2.0, 2.0], 0.8, dims=[0, 1], n_nodes=128)
    means = torch.tensor([[1.35, 1.4], [2.0, 2.0]], dtype=F64, requires_grad=True)
    chol = (0.1 * torch.eye(2, dtype=F64)).requires_grad_(True)

    def f(m: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
        return obstacle.violation_probability(m, L @ L.T)

    assert torch.autograd.gradcheck(f, (means, chol), atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("K", [2, 3])
def test_isotropic_gradient_matches_noncentral_chi2(K: int) -> None:
    """Default nodes, repeated eigenvalues: the autograd gradient w.r.t. the mean and along
    cov = sigma^2 I agrees with finite differences of scipy's noncentral chi-square CDF."""
    r, sigma2 = 0.8, 0.01
    center = torch.full((K,), 2.0, dtype=F64)
    obstacle = EllipsoidObstacle.circle(center.tolist(), r, dims=list(range(K)))
    mean = torch.tensor([1.35, 1.4, 2.1][:K], dtype=F64, requires_grad=True)
    cov = (sigma2 * torch.eye(K, dtype=F64)).requires_grad_(True)
    p = obstacle.violation_probability(mean, cov)
    g_mean, g_cov = torch.autograd.grad(p, (mean, cov))
    d = (mean - center).detach().numpy()

    def ref(delta: np.ndarray, s2: float) -> float:
        return float(ncx2.cdf(r**2 / s2, K, float(delta @ delta) / s2))

    assert float(p.detach()) == pytest.approx(ref(d, sigma2), abs=ACC_ELLIPSOID)
    h = 1e-6
    for i in range(K):
        e = np.zeros(K)
        e[i] = h
        fd = (ref(d + e, sigma2) - ref(d - e, sigma2)) / (2 * h)
        assert float(g_mean[i]) == pytest.approx(fd, abs=1e-5)
    fd_s2 = (ref(d, sigma2 + h * sigma2) - ref(d, sigma2 - h * sigma2)) / (2 * h * sigma2)
    assert float(g_cov.diagonal().sum()) == pytest.approx(fd_s2, rel=1e-5, abs=1e-4)


def test_gradients_flow_and_are_finite_for_singular_covariances() -> None:
    v = torch.tensor([1.0, 0.5, -0.3, 0.2, 0.7], dtype=F64)
    for cov in (torch.outer(v, v), torch.zeros(5, 5, dtype=F64), torch.diag(v.abs() * (v > 0))):
        for name in GRAD_CASES:
            constraint, mean, _, _ = CASES[name]
            D = mean.shape[-1]
            m = mean.clone().requires_grad_(True)
            c = cov[:D, :D].clone().requires_grad_(True)
            for method in ("exact", "bound"):
                kwargs = {} if method == "exact" else {"method": method}
                p = constraint.violation_probability(m, c, **kwargs)
                gm, gc = torch.autograd.grad(p, (m, c))
                assert torch.isfinite(p) and 0 <= float(p.detach()) <= 1, (name, method)
                assert torch.isfinite(gm).all() and torch.isfinite(gc).all(), (name, method)


@pytest.mark.parametrize("name", ["box2_crossing", "ellipsoid2_circle", "box3_inside"])
def test_singular_covariance_matches_monte_carlo(name: str) -> None:
    constraint, mean, _, acc = CASES[name]
    D = mean.shape[-1]
    g = torch.Generator().manual_seed(5)
    L = torch.randn(D, 1, generator=g, dtype=F64)
    cov_1 = L @ L.T * 0.3  # rank one
    p = constraint.violation_probability(mean, cov_1)
    mc = _mc_probability(constraint, mean, cov_1)
    assert abs(float(p) - mc) <= _mc_tol(float(p), max(acc, 1e-4)), (float(p), mc)


# ------------------------------------------------------------------------------------------------
# batching, dtype, degenerate cases
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CASES))
def test_batch_matches_loop(name: str) -> None:
    constraint, mean, cov, _ = CASES[name]
    D = mean.shape[-1]
    g = torch.Generator().manual_seed(3)
    means = mean + 0.3 * torch.randn(3, 2, D, generator=g, dtype=F64)
    covs = torch.stack([cov, 0.5 * cov + 0.1 * torch.eye(D, dtype=F64)])  # (2, D, D) broadcasts
    for method in ("exact", "bound"):
        kwargs = {} if method == "exact" else {"method": method}
        batched = constraint.violation_probability(means, covs, **kwargs)
        assert batched.shape == (3, 2)
        for i in range(3):
            for j in range(2):
                single = constraint.violation_probability(means[i, j], covs[j], **kwargs)
                assert float(batched[i, j]) == pytest.approx(float(single), abs=1e-12)
    # the value is pointwise and batched too
    x = means.reshape(6, D)
    assert constraint.value(x).shape == (6,)
    assert constraint.violated(x).dtype == torch.bool


@pytest.mark.parametrize("name", list(CASES))
def test_zero_covariance_is_indicator(name: str) -> None:
    constraint, mean, _, _ = CASES[name]
    D = mean.shape[-1]
    g = torch.Generator().manual_seed(4)
    means = torch.cat([mean[None], mean + 1.5 * torch.randn(40, D, generator=g, dtype=F64)])
    for method in ("exact", "bound"):
        kwargs = {} if method == "exact" else {"method": method}
        p = constraint.violation_probability(means, torch.zeros(D, D, dtype=F64), **kwargs)
        assert torch.equal(p, constraint.violated(means).to(F64)), (name, method)


def test_zero_covariance_boundary_is_safe() -> None:
    zero2 = torch.zeros(2, 2, dtype=F64)
    # on the boundary of every constraint: g = 0, which is safe, so probability 0
    half = HalfspaceConstraint([1.0, 1.0], 1.0)
    assert float(half.value(torch.tensor([0.5, 0.5]))) == 0.0
    assert float(half.violation_probability(torch.tensor([0.5, 0.5]), zero2)) == 0.0
    inside = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 1])
    keepout = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 1], safe_inside=False)
    circle = EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 1])
    edge = torch.tensor([1.0, 0.0], dtype=F64)
    for c in (inside, keepout, circle):
        assert float(c.value(edge)) == 0.0
        assert not bool(c.violated(edge))
        for method in ("exact", "bound"):
            assert float(c.violation_probability(edge, zero2, method=method)) == 0.0
    # just across the boundary
    out = torch.tensor([1.0 + 1e-12, 0.0], dtype=F64)
    into = torch.tensor([1.0 - 1e-12, 0.0], dtype=F64)
    assert float(inside.violation_probability(out, zero2)) == 1.0
    assert float(keepout.violation_probability(into, zero2)) == 1.0
    assert float(circle.violation_probability(into, zero2)) == 1.0


def test_partially_deterministic_state() -> None:
    """Zero variance in one constrained coordinate: the probability factorises."""
    box = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 1], safe_inside=False)
    cov = torch.tensor([[0.0, 0.0], [0.0, 0.49]], dtype=F64)
    p_in = box.violation_probability(torch.tensor([0.5, 0.2], dtype=F64), cov)
    assert float(p_in) == pytest.approx(norm.cdf(0.8 / 0.7) - norm.cdf(-1.2 / 0.7), abs=1e-14)
    p_out = box.violation_probability(torch.tensor([1.5, 0.2], dtype=F64), cov)
    assert float(p_out) == 0.0
    circle = EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 1])
    p_c = circle.violation_probability(torch.tensor([0.6, 0.0], dtype=F64), cov)
    assert float(p_c) == pytest.approx(norm.cdf(0.8 / 0.7) - norm.cdf(-0.8 / 0.7), abs=1e-12)


def test_infinite_bounds() -> None:
    mean = torch.tensor([0.2, -0.1, 0.4], dtype=F64)
    cov = S3
    # one-sided box == half-space
    box = BoxConstraint([-INF], [1.0], dims=[2])
    half = HalfspaceConstraint([0.0, 0.0, 1.0], 1.0)
    assert float(box.violation_probability(mean, cov)) == pytest.approx(
        float(half.violation_probability(mean, cov)), abs=1e-15
    )
    # an unbounded coordinate drops out of a K = 2 and a K = 3 box
    b1 = BoxConstraint([-1.0], [0.5], dims=[0], safe_inside=False)
    b2 = BoxConstraint([-1.0, -INF], [0.5, INF], dims=[0, 1], safe_inside=False)
    b3 = BoxConstraint([-1.0, -INF, -INF], [0.5, INF, INF], dims=[0, 1, 2], safe_inside=False)
    p1 = float(b1.violation_probability(mean, cov))
    assert float(b2.violation_probability(mean, cov)) == pytest.approx(p1, abs=1e-14)
    assert float(b3.violation_probability(mean, cov)) == pytest.approx(p1, abs=1e-10)
    # fully unbounded boxes
    everywhere = BoxConstraint([-INF, -INF], [INF, INF], dims=[0, 1], safe_inside=False)
    nowhere = BoxConstraint([-INF, -INF], [INF, INF], dims=[0, 1])
    assert float(everywhere.violation_probability(mean, cov)) == 1.0
    assert float(nowhere.violation_probability(mean, cov)) == 0.0
    assert float(everywhere.value(mean)) == INF and float(nowhere.value(mean)) == -INF


def test_values() -> None:
    x = torch.tensor([[0.5, 2.0, -0.2], [1.5, 0.0, 0.0]], dtype=F64)
    box = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 2])
    assert torch.allclose(box.value(x), torch.tensor([-0.5, 0.5], dtype=F64))
    keepout = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 2], safe_inside=False)
    assert torch.allclose(keepout.value(x), torch.tensor([0.5, -0.5], dtype=F64))
    circle = EllipsoidObstacle.circle([0.0, 0.0], 2.0, dims=[1, 0])
    assert torch.allclose(circle.value(x), 1 - (x[:, 0] ** 2 + x[:, 1] ** 2) / 4)
    half = HalfspaceConstraint([1.0, 0.0, -1.0], 0.5)
    assert torch.allclose(half.value(x), x[:, 0] - x[:, 2] - 0.5)


def test_dtype_follows_inputs() -> None:
    for name in ("halfspace", "box2_crossing", "box3_inside", "ellipsoid2_rotated"):
        constraint, mean, cov, _ = CASES[name]
        p32 = constraint.violation_probability(mean.float(), cov.float())
        p64 = constraint.violation_probability(mean, cov)
        assert p32.dtype == torch.float32 and p64.dtype == F64
        assert float(p32) == pytest.approx(float(p64), abs=1e-4)
        # lists become float64
        p_list = constraint.violation_probability(mean.tolist(), cov.tolist())
        assert p_list.dtype == F64
        assert float(p_list) == float(p64)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.01, 3.0),
    shift=st.floats(-2.0, 2.0),
)
def test_bounds_never_below_exact(seed: int, scale: float, shift: float) -> None:
    g = torch.Generator().manual_seed(seed)
    L = scale * torch.randn(3, 3, generator=g, dtype=F64)
    cov = L @ L.T
    mean = shift + torch.randn(3, generator=g, dtype=F64)
    constraints = [
        (BoxConstraint([-1.0, -0.5], [1.0, 2.0], dims=[0, 2]), ACC_EXACT),
        (BoxConstraint([-1.0, -0.5], [1.0, 2.0], dims=[0, 2], safe_inside=False), ACC_EXACT),
        (BoxConstraint([-1.0, -0.5, -2], [1.0, 2.0, 0.3], dims=[0, 2, 1]), ACC_QMC),
        (EllipsoidObstacle([0.3, 0.0], [[1.0, 0.4], [0.4, 2.0]], dims=[1, 0]), ACC_ELLIPSOID),
        (EllipsoidObstacle.circle([0.3, 0.0, -0.2], 1.2, dims=[1, 0, 2]), ACC_ELLIPSOID),
    ]
    for c, acc in constraints:
        exact = float(c.violation_probability(mean, cov))
        bound = float(c.violation_probability(mean, cov, method="bound"))
        assert 0.0 <= exact <= 1.0
        assert exact - acc <= bound <= 1.0


# ------------------------------------------------------------------------------------------------
# input validation
# ------------------------------------------------------------------------------------------------


def test_constraint_is_abstract() -> None:
    with pytest.raises(TypeError):
        Constraint()  # type: ignore[abstract]
    assert issubclass(BoxConstraint, Constraint) and issubclass(EllipsoidObstacle, Constraint)


def test_validation_errors() -> None:
    half = HalfspaceConstraint([1.0, 2.0], 0.0)
    box = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 3])
    circle = EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 1])
    eye2 = torch.eye(2, dtype=F64)
    with pytest.raises(ValueError, match="mean"):
        half.violation_probability(torch.zeros(3), torch.eye(3))
    with pytest.raises(ValueError, match="cov"):
        half.violation_probability(torch.zeros(2), torch.eye(3))
    with pytest.raises(ValueError, match=r"cov.*\(3, 2\)"):
        circle.violation_probability(torch.zeros(2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="x"):
        half.value(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="mean"):
        circle.violation_probability(torch.tensor([0.0, math.nan]), eye2)
    with pytest.raises(ValueError, match="cov"):
        circle.violation_probability(torch.zeros(2), torch.tensor([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="cov"):
        circle.violation_probability(torch.zeros(2), torch.tensor([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="do not broadcast"):
        circle.violation_probability(torch.zeros(3, 2), eye2.expand(4, 2, 2))
    # dims against the state dimension, at call time
    with pytest.raises(ValueError, match=r"dims.*D=3"):
        box.violation_probability(torch.zeros(3), torch.eye(3))
    with pytest.raises(ValueError, match=r"dims.*D=3"):
        box.value(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="dims"):
        EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 5]).violation_probability(
            torch.zeros(2), eye2
        )
    # construction
    with pytest.raises(ValueError, match="empty box"):
        BoxConstraint([-1.0, 1.0], [1.0, 1.0], dims=[0, 1])
    with pytest.raises(ValueError, match="low"):
        BoxConstraint([-1.0, -1.0, 0.0], [1.0, 1.0], dims=[0, 1])
    with pytest.raises(ValueError, match="high"):
        BoxConstraint([-1.0, -1.0], [1.0], dims=[0, 1])
    with pytest.raises(ValueError, match="dims"):
        BoxConstraint([-1.0], [1.0], dims=[-1])
    with pytest.raises(ValueError, match="dims"):
        BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[2, 2])
    with pytest.raises(ValueError, match="dims"):
        BoxConstraint([], [], dims=[])
    with pytest.raises(ValueError, match="method"):
        BoxConstraint([-1.0], [1.0], dims=[0], method="approx")
    with pytest.raises(ValueError, match="method"):
        circle.violation_probability(torch.zeros(2), eye2, method="mc")
    with pytest.raises(ValueError, match="method"):
        half.violation_probability(torch.zeros(2), eye2, method="mc")
    with pytest.raises(ValueError, match="shape"):
        EllipsoidObstacle([0.0, 0.0], [[1.0, 0.0], [0.0, -1.0]], dims=[0, 1])
    with pytest.raises(ValueError, match="shape"):
        EllipsoidObstacle([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]], dims=[0, 1])
    with pytest.raises(ValueError, match="shape"):
        EllipsoidObstacle([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]], dims=[0, 1])
    with pytest.raises(ValueError, match="shape"):
        EllipsoidObstacle([0.0, 0.0], torch.eye(3), dims=[0, 1])
    with pytest.raises(ValueError, match="center"):
        EllipsoidObstacle([0.0], torch.eye(2), dims=[0, 1])
    with pytest.raises(ValueError, match="radius"):
        EllipsoidObstacle.circle([0.0, 0.0], 0.0, dims=[0, 1])
    with pytest.raises(ValueError, match="a"):
        HalfspaceConstraint([0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="b"):
        HalfspaceConstraint([1.0, 0.0], math.inf)
