r"""State constraints with differentiable violation probabilities under a Gaussian state.

Sign convention (used throughout this module)
----------------------------------------------
A constraint is a function :math:`g(x)` of the state with :math:`g(x) \le 0` on the SAFE side and
:math:`g(x) > 0` on the unsafe side. The boundary :math:`g(x) = 0` counts as safe. Every
probability returned here is a probability of VIOLATION,

.. math:: p(m, S) = P\big(g(x) > 0\big), \qquad x \sim \mathcal N(m, S),

so a safe-policy constraint reads ``violation_probability(mean, cov) <= delta``.

Shapes and dtypes
-----------------
``x: (..., D)``, ``mean: (..., D)``, ``cov: (..., D, D)``; batch dimensions come first and
broadcast between ``mean`` and ``cov``; the result has the broadcast batch shape ``(...)``. Inputs
that are not floating tensors become float64; otherwise the dtype (promoted between ``mean`` and
``cov``) and the device of ``mean`` are kept. All probabilities are differentiable with respect to
``mean`` and ``cov`` by torch autograd, so they can be used as penalties or chance constraints in
policy search.

Singular covariances
--------------------
Covariances may be singular, including ``cov = 0``. A variance below a tiny floor
(:math:`\sqrt{\text{tiny}}`, about ``1.5e-154`` in float64 and ``1.1e-19`` in float32, in the
units of the state, or of the ellipsoid's whitened frame for :class:`EllipsoidObstacle`) is
treated as exactly zero; the corresponding coordinate is then deterministic and the probability
becomes the indicator of the mean violating, with the boundary counted as safe (``g(m) = 0``
gives probability 0). No NaN is produced in values or gradients.

Contents
--------
* :func:`bivariate_normal_cdf` -- :math:`P(X \le h, Y \le k)` for a standard bivariate normal
  with correlation :math:`\rho` (Drezner--Wesolowsky/Genz Gauss--Legendre formulas, ~1e-15).
* :func:`mvn_rectangle_probability` -- :math:`P(\text{low} \le x \le \text{high})` for a correlated
  Gaussian (exact formulas for K <= 2, Genz's separation of variables with a fixed scrambled Sobol'
  point set for K >= 3).
* :func:`quadratic_form_cdf` -- :math:`P(x^\top A x < t)` for a Gaussian :math:`x` (a generalised
  noncentral chi-square CDF) by nested Gauss--Legendre quadrature in the Gaussian's eigenframe.
* :class:`Constraint` and the constraints :class:`HalfspaceConstraint`, :class:`BoxConstraint`,
  :class:`EllipsoidObstacle`.
"""

from __future__ import annotations

import abc
import functools
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from safe_pilco._validation import as_tensor, check_finite, check_gaussian, check_last_dims

__all__ = [
    "BoxConstraint",
    "Constraint",
    "EllipsoidObstacle",
    "HalfspaceConstraint",
    "bivariate_normal_cdf",
    "mvn_rectangle_probability",
    "quadratic_form_cdf",
]

#: Standardised bound used in place of +-inf (Phi(-50) underflows to exactly 0 in float64).
_BIG = 50.0
#: Gauss--Legendre nodes of the bivariate normal formulas (Genz uses at most 20).
_BVN_NODES = 20
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_METHODS = ("exact", "bound")

#: Default Sobol' points of the K >= 3 box probability (stated accuracy 1e-4, measured 4e-6).
DEFAULT_QMC_POINTS = 4096
#: Seed of the fixed scrambled Sobol' point set (fixed points keep the estimate differentiable).
QMC_SEED = 20240531


# ------------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------------


def _tensor(value: object, name: str) -> Tensor:
    """Like :func:`as_tensor`, but Python numbers and lists become float64 (not float32).

    Tensors and floating numpy arrays keep their dtype.
    """
    if isinstance(value, Tensor) or (
        isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating)
    ):
        return as_tensor(value, name)
    return as_tensor(value, name, dtype=torch.float64)


def _var_floor(dtype: torch.dtype) -> float:
    """Variances at or below this are treated as exactly zero (``sqrt(tiny)`` of the dtype)."""
    return math.sqrt(torch.finfo(dtype).tiny)


def _icdf_clip(dtype: torch.dtype) -> tuple[float, float]:
    """Clip range of the argument of ``ndtri`` (keeps values and gradients finite)."""
    finfo = torch.finfo(dtype)
    return finfo.tiny**0.6, 1.0 - finfo.eps


@functools.lru_cache(maxsize=64)
def _gauss_legendre_np(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.polynomial.legendre.leggauss(n)


def _gauss_legendre(n: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Gauss--Legendre nodes and weights on ``[-1, 1]``."""
    x, w = _gauss_legendre_np(n)
    return (
        torch.as_tensor(x, dtype=dtype, device=device),
        torch.as_tensor(w, dtype=dtype, device=device),
    )


def _cosine_rule(n: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    r"""Nodes ``u`` in (0, 1) and weights (summing to 1) of :math:`\int_0^1 f(u)\,du`.

    Gauss--Legendre in :math:`\psi \in (0, \pi)` after :math:`u = (1 - \cos\psi)/2`; the
    substitution removes square-root singularities of ``f`` at both ends of the interval. The
    weights are normalised to sum to exactly 1 (they do to round-off anyway), so that constant
    integrands, e.g. deterministic coordinates, are integrated exactly.
    """
    x, w = _gauss_legendre(n, dtype, device)
    psi = 0.5 * math.pi * (x + 1.0)
    wts = w * torch.sin(psi)
    return 0.5 * (1.0 - torch.cos(psi)), wts / wts.sum()


@functools.lru_cache(maxsize=32)
def _sobol_np(dim: int, n: int, seed: int) -> Tensor:
    engine = torch.quasirandom.SobolEngine(dimension=dim, scramble=True, seed=seed)
    return engine.draw(n, dtype=torch.float64)


def _sobol(dim: int, n: int, seed: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """A fixed scrambled Sobol' point set ``(n, dim)`` in [0, 1)."""
    return _sobol_np(dim, n, seed).to(dtype=dtype, device=device)


def _interval_prob(lo: Tensor, hi: Tensor) -> Tensor:
    r"""Standard normal :math:`P(lo < Z < hi) = \Phi(hi) - \Phi(lo)` (0 where ``lo >= hi``).

    Evaluated on the side of zero where both CDF values are small, so that intervals in the upper
    tail keep their accuracy. Arguments must be finite (use :data:`_BIG` for infinity).
    """
    upper = lo > 0
    p = torch.where(
        upper,
        torch.special.ndtr(-lo) - torch.special.ndtr(-hi),
        torch.special.ndtr(hi) - torch.special.ndtr(lo),
    )
    return p.clamp_min(0.0)


def _truncated_normal_icdf(lo: Tensor, hi: Tensor, prob: Tensor, u: Tensor) -> Tensor:
    r"""The point :math:`z \in (lo, hi)` with :math:`P(lo < Z < z) = u\,P(lo < Z < hi)`.

    Intervals right of zero are handled by reflection (``z = -z'`` with ``z'`` in
    ``(-hi, -lo)``) so that the inverse CDF is always taken of values away from 1.
    """
    reflect = (lo + hi) > 0
    base = torch.where(reflect, torch.special.ndtr(-hi), torch.special.ndtr(lo))
    low_clip, high_clip = _icdf_clip(lo.dtype)
    z = torch.special.ndtri((base + u * prob).clamp(low_clip, high_clip))
    return torch.where(reflect, -z, z)


def _prob_positive(mu: Tensor, var: Tensor) -> Tensor:
    r""":math:`P(y > 0)` for :math:`y \sim \mathcal N(\mu, \text{var})`; indicator of
    :math:`\mu > 0` where ``var`` is (numerically) zero."""
    random = var > _var_floor(var.dtype)
    sd = torch.sqrt(torch.where(random, var, torch.ones_like(var)))
    p = torch.special.ndtr((mu / sd).clamp(-_BIG, _BIG))
    return torch.where(random, p, (mu > 0).to(mu.dtype))


def _standardise_bounds(
    low: Tensor, high: Tensor, m: Tensor, var: Tensor, closed: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    r"""Standardised bounds :math:`\alpha = (l - m)/\sigma`, :math:`\beta = (h - m)/\sigma`.

    ``low, high`` broadcast against ``m, var: (..., K)``; infinities become :math:`\mp` ``_BIG``
    and all values are clipped to ``[-_BIG, _BIG]`` (gradients stay finite). Deterministic
    coordinates (variance below the floor) get ``(-_BIG, _BIG)`` if the mean lies in the interval
    (closed interval if ``closed``, open otherwise) and the empty interval ``(_BIG, _BIG)``
    otherwise. Returns ``alpha, beta, random, sd`` with ``sd = 1`` in deterministic coordinates.
    """
    random = var > _var_floor(var.dtype)
    sd = torch.sqrt(torch.where(random, var, torch.ones_like(var)))
    low_f = torch.where(torch.isfinite(low), low, torch.zeros_like(low))
    high_f = torch.where(torch.isfinite(high), high, torch.zeros_like(high))
    alpha = ((low_f - m) / sd).clamp(-_BIG, _BIG)
    beta = ((high_f - m) / sd).clamp(-_BIG, _BIG)
    alpha = torch.where(low == -math.inf, -_BIG, alpha)
    alpha = torch.where(low == math.inf, _BIG, alpha)
    beta = torch.where(high == math.inf, _BIG, beta)
    beta = torch.where(high == -math.inf, -_BIG, beta)
    if closed:
        inside = (m >= low) & (m <= high)
    else:
        inside = (m > low) & (m < high)
    alpha = torch.where(random, alpha, torch.where(inside, -_BIG, _BIG))
    beta = torch.where(random, beta, _BIG)
    return alpha, beta, random, sd


def _prepare_gaussian(mean: object, cov: object, dim: int | None = None) -> tuple[Tensor, Tensor]:
    """Convert, validate and broadcast ``mean: (..., D)`` and ``cov: (..., D, D)``."""
    mean_t = _tensor(mean, "mean")
    cov_t = _tensor(cov, "cov")
    dtype = torch.promote_types(mean_t.dtype, cov_t.dtype)
    mean_t = mean_t.to(dtype=dtype)
    cov_t = cov_t.to(dtype=dtype, device=mean_t.device)
    if dim is None:
        check_last_dims(mean_t, "mean", (None,), "(..., D)")
        dim = mean_t.shape[-1]
        if dim == 0:
            raise ValueError(
                f"mean: expected a non-empty state (..., D), got {tuple(mean_t.shape)}"
            )
    check_gaussian(mean_t, cov_t, dim, "mean", "cov")
    batch = torch.broadcast_shapes(mean_t.shape[:-1], cov_t.shape[:-2])
    cov_t = 0.5 * (cov_t + cov_t.transpose(-1, -2))  # symmetric gradients
    return mean_t.expand(*batch, dim), cov_t.expand(*batch, dim, dim)


def _check_method(method: str) -> str:
    if method not in _METHODS:
        raise ValueError(f"method: expected one of {_METHODS}, got {method!r}")
    return method


def _check_dims(dims: object) -> tuple[int, ...]:
    """Validate a sequence of distinct non-negative state indices."""
    if isinstance(dims, (int, np.integer)) and not isinstance(dims, bool):
        dims = (int(dims),)
    if isinstance(dims, Tensor):
        dims = dims.tolist()
    try:
        items = list(dims)  # type: ignore[call-overload]
    except TypeError as exc:
        raise ValueError(f"dims: expected a sequence of state indices, got {dims!r}") from exc
    out = []
    for d in items:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)):
            raise ValueError(f"dims: expected integer state indices, got {items!r}")
        if d < 0:
            raise ValueError(f"dims: expected non-negative state indices, got {items!r}")
        out.append(int(d))
    if not out:
        raise ValueError("dims: expected at least one state index, got an empty sequence")
    if len(set(out)) != len(out):
        raise ValueError(f"dims: expected distinct state indices, got {items!r}")
    return tuple(out)


def _check_dims_in_range(dims: tuple[int, ...], dim: int, name: str, shape: tuple) -> None:
    if max(dims) >= dim:
        raise ValueError(
            f"dims: state index {max(dims)} out of range for state dimension D={dim} "
            f"({name} has shape {shape})"
        )


def _marginal(mean: Tensor, cov: Tensor, dims: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """``mean[..., dims]`` and ``cov[..., dims, dims]``."""
    idx = torch.as_tensor(dims, dtype=torch.long, device=mean.device)
    return mean.index_select(-1, idx), cov.index_select(-1, idx).index_select(-2, idx)


def _prepare_state(x: object, dim: int | None, dims: tuple[int, ...] | None = None) -> Tensor:
    xt = _tensor(x, "x")
    if dim is None:
        check_last_dims(xt, "x", (None,), "(..., D)")
    else:
        check_last_dims(xt, "x", (dim,), f"(..., {dim})")
    check_finite(xt, "x")
    if dims is not None:
        _check_dims_in_range(dims, xt.shape[-1], "x", tuple(xt.shape))
    return xt


# ------------------------------------------------------------------------------------------------
# bivariate normal CDF
# ------------------------------------------------------------------------------------------------


def _bvn_upper(h: Tensor, k: Tensor, r: Tensor) -> Tensor:
    r"""Upper orthant :math:`L(h, k; r) = P(X > h, Y > k)`, standard bivariate normal.

    ``h, k`` finite (clipped to ``[-_BIG, _BIG]``), ``r`` in ``[-1, 1]``, all broadcast.

    For :math:`|r| < 0.925` (Drezner & Wesolowsky 1990; Genz 2004), with
    :math:`\partial L/\partial r = \varphi_2(h, k; r)` and :math:`r = \sin\theta`,

    .. math:: L = \Phi(-h)\Phi(-k) + \frac{1}{2\pi}\int_0^{\arcsin r}
              \exp\Big(-\frac{h^2 + k^2 - 2hk\sin\theta}{2\cos^2\theta}\Big)\,d\theta .

    For :math:`|r| \ge 0.925` (take :math:`r > 0`; negative :math:`r` uses
    :math:`L(h, k; r) = \Phi(-h) - L(h, -k; -r)`), integrate from :math:`r` to 1 with
    :math:`x = \sqrt{1 - s^2}`, :math:`a = \sqrt{1 - r^2}`, :math:`b = |h - k|`:

    .. math:: L = \Phi(-\max(h, k)) - \frac{1}{2\pi}\int_0^a
              e^{-b^2/(2x^2)}\,f(x)\,dx, \qquad
              f(x) = \frac{\exp(-hk/(1 + \sqrt{1 - x^2}))}{\sqrt{1 - x^2}} .

    The expansion :math:`f(x) = e^{-hk/2}(1 + c x^2 + c d x^4) + O(x^6)` with
    :math:`c = (4 - hk)/8`, :math:`d = (12 - hk)/16` is integrated in closed form
    (:math:`I_0 = a e^{-b^2/2a^2} - b\sqrt{2\pi}\,\Phi(-b/a)`,
    :math:`I_{n} = (a^{2n+1} e^{-b^2/2a^2} - b^2 I_{n-1})/(2n+1)` for
    :math:`\int_0^a x^{2n} e^{-b^2/2x^2} dx`) and the smooth remainder by 20-point
    Gauss--Legendre. Exponentials are combined in log space so that nothing overflows.
    """
    dtype, device = h.dtype, h.device
    x, w = _gauss_legendre(_BVN_NODES, dtype, device)
    h, k, r = torch.broadcast_tensors(h, k, r)
    ar = r.abs()
    low = ar < 0.925
    # ---- |r| < 0.925
    r_lo = torch.where(low, r, torch.zeros_like(r))
    th = torch.asin(r_lo)
    sn = torch.sin(th[..., None] * (0.5 * (x + 1.0)))
    hk = (h * k)[..., None]
    hs = (0.5 * (h * h + k * k))[..., None]
    integrand = torch.exp((sn * hk - hs) / (1.0 - sn * sn))
    l_low = (w * integrand).sum(-1) * th / (4.0 * math.pi) + torch.special.ndtr(
        -h
    ) * torch.special.ndtr(-k)
    # ---- |r| >= 0.925 (|r| = 1 exactly: the integral vanishes)
    neg = r < 0
    kk = torch.where(neg, -k, k)
    one = ar >= 1.0
    r_hi = torch.where(low | one, torch.full_like(ar, 0.95), ar)
    a = torch.sqrt((1.0 - r_hi) * (1.0 + r_hi))
    hk2 = h * kk
    b = (h - kk).abs()
    bs = b * b
    c = (4.0 - hk2) / 8.0
    d = (12.0 - hk2) / 16.0
    e_a = torch.exp(-0.5 * hk2 - bs / (2.0 * a * a))
    j0 = a * e_a - b * _SQRT_2PI * torch.exp(-0.5 * hk2 + torch.special.log_ndtr(-b / a))
    j1 = (a**3 * e_a - bs * j0) / 3.0
    j2 = (a**5 * e_a - bs * j1) / 5.0
    xs = a[..., None] * (0.5 * (x + 1.0))
    x2 = xs * xs
    rs = torch.sqrt(1.0 - x2)
    bsx = bs[..., None] / (2.0 * x2)
    hkx = hk2[..., None]
    rem = torch.exp(-bsx - hkx / (1.0 + rs)) / rs - torch.exp(-bsx - 0.5 * hkx) * (
        1.0 + c[..., None] * x2 * (1.0 + d[..., None] * x2)
    )
    integral = (j0 + c * j1 + c * d * j2 + 0.5 * a * (w * rem).sum(-1)) / (2.0 * math.pi)
    integral = torch.where(one, torch.zeros_like(integral), integral)
    l_pos = torch.special.ndtr(-torch.maximum(h, kk)) - integral
    l_neg = _interval_prob(h, kk) + integral
    l_high = torch.where(neg, l_neg, l_pos)
    return torch.where(low, l_low, l_high).clamp(0.0, 1.0)


def _bvn_cdf(h: Tensor, k: Tensor, rho: Tensor) -> Tensor:
    """Unchecked :math:`P(X \\le h, Y \\le k)`; ``h, k`` may be infinite."""
    return _bvn_upper(-h.clamp(-_BIG, _BIG), -k.clamp(-_BIG, _BIG), rho.clamp(-1.0, 1.0))


def bivariate_normal_cdf(h: object, k: object, rho: object) -> Tensor:
    r"""Standard bivariate normal CDF :math:`\Phi_2(h, k; \rho) = P(X \le h, Y \le k)`.

    :math:`(X, Y)` has zero means, unit variances and correlation :math:`\rho`. Computed with the
    Gauss--Legendre formulas of Drezner & Wesolowsky (1990) as refined by Genz (2004, "Numerical
    computation of rectangular bivariate and trivariate normal and t probabilities"): absolute
    error about 1e-15 for all :math:`\rho \in [-1, 1]` (checked against adaptive quadrature in the
    tests), differentiable in ``h``, ``k`` and ``rho`` (the gradient in ``rho`` at exactly
    :math:`|\rho| = 1` is returned as 0).

    Args:
        h, k: upper limits, broadcastable tensors; ``+-inf`` allowed, NaN not.
        rho: correlation(s) in ``[-1, 1]``, broadcastable against ``h`` and ``k``.

    Returns:
        The CDF values with the broadcast shape of ``h``, ``k`` and ``rho``.
    """
    h_t = _tensor(h, "h")
    k_t = _tensor(k, "k")
    r_t = _tensor(rho, "rho")
    dtype = torch.promote_types(torch.promote_types(h_t.dtype, k_t.dtype), r_t.dtype)
    h_t, k_t, r_t = (t.to(dtype=dtype, device=h_t.device) for t in (h_t, k_t, r_t))
    for t, name in ((h_t, "h"), (k_t, "k")):
        if bool(torch.isnan(t).any()):
            raise ValueError(f"{name}: expected no NaN entries, got shape {tuple(t.shape)}")
    check_finite(r_t, "rho")
    if bool((r_t.abs() > 1.0).any()):
        raise ValueError(
            f"rho: expected correlations in [-1, 1], got max |rho| = {float(r_t.abs().max()):.6g}"
        )
    try:
        torch.broadcast_shapes(h_t.shape, k_t.shape, r_t.shape)
    except RuntimeError as exc:
        raise ValueError(
            f"h {tuple(h_t.shape)}, k {tuple(k_t.shape)} and rho {tuple(r_t.shape)}: shapes do "
            "not broadcast"
        ) from exc
    return _bvn_cdf(h_t, k_t, r_t)


# ------------------------------------------------------------------------------------------------
# rectangle probabilities
# ------------------------------------------------------------------------------------------------


def _genz_qmc(alpha: Tensor, beta: Tensor, corr: Tensor, points: Tensor) -> Tensor:
    r"""Genz's separation-of-variables estimate of :math:`P(\alpha < z < \beta)`,
    :math:`z \sim \mathcal N(0, R)`.

    ``alpha, beta: (..., K)`` finite standardised bounds (``+-_BIG`` = infinite), ``corr:
    (..., K, K)`` correlation matrix, ``points: (N, K - 1)`` in [0, 1). With the Cholesky factor
    :math:`R = CC^\top`, :math:`z = Cy`, the probability is the integral over the unit cube of
    :math:`\prod_i (e_i - d_i)`, with :math:`d_i, e_i = \Phi((\alpha_i, \beta_i - \sum_{j<i}
    C_{ij} y_j)/C_{ii})` and :math:`y_j = \Phi^{-1}(d_j + w_j (e_j - d_j))` (Genz 1992). The
    variables are first ordered by increasing marginal interval probability (Genz & Bretz), then
    the integral is averaged over the fixed point set, which keeps the estimate a smooth function
    of the bounds and the correlations.
    """
    K = alpha.shape[-1]
    dtype, device = alpha.dtype, alpha.device
    with torch.no_grad():
        order = torch.argsort(_interval_prob(alpha, beta), dim=-1)
    alpha = torch.gather(alpha, -1, order)
    beta = torch.gather(beta, -1, order)
    corr = torch.gather(corr, -1, order[..., None, :].expand(corr.shape))
    corr = torch.gather(corr, -2, order[..., :, None].expand(corr.shape))
    eye = torch.eye(K, dtype=dtype, device=device)
    jitter = 1e3 * torch.finfo(dtype).eps
    for _ in range(8):
        chol, info = torch.linalg.cholesky_ex(corr + jitter * eye)
        if not bool((info > 0).any()):
            break
        jitter *= 100.0
    lo_inf = alpha <= -_BIG
    hi_inf = beta >= _BIG
    ys: list[Tensor] = []
    f: Tensor | None = None
    for i in range(K):
        cii = chol[..., i, i, None]
        s = torch.zeros((), dtype=dtype, device=device)
        for j in range(i):
            s = s + chol[..., i, j, None] * ys[j]
        lo = ((alpha[..., i, None] - s) / cii).clamp(-_BIG, _BIG)
        hi = ((beta[..., i, None] - s) / cii).clamp(-_BIG, _BIG)
        lo = torch.where(lo_inf[..., i, None], -_BIG, lo)
        hi = torch.where(hi_inf[..., i, None], _BIG, hi)
        p = _interval_prob(lo, hi)
        f = p if f is None else f * p
        if i < K - 1:
            ys.append(_truncated_normal_icdf(lo, hi, p, points[:, i]))
    assert f is not None
    return f.expand(*alpha.shape[:-1], points.shape[0]).mean(-1)


def _rectangle_prob(
    low: Tensor,
    high: Tensor,
    m: Tensor,
    S: Tensor,
    *,
    closed: bool,
    n_points: int,
    seed: int,
) -> Tensor:
    """Unchecked :func:`mvn_rectangle_probability` (``m: (..., K)``, ``S: (..., K, K)``)."""
    K = m.shape[-1]
    var = torch.diagonal(S, dim1=-2, dim2=-1)
    alpha, beta, random, sd = _standardise_bounds(low, high, m, var, closed)
    if K == 1:
        return _interval_prob(alpha[..., 0], beta[..., 0])
    both = random[..., :, None] & random[..., None, :]
    corr = (S / (sd[..., :, None] * sd[..., None, :])).clamp(-1.0, 1.0)
    eye = torch.eye(K, dtype=m.dtype, device=m.device)
    corr = torch.where(both, corr, eye)
    corr = torch.where(eye.bool(), eye, corr)
    if K == 2:
        rho = corr[..., 0, 1]
        h = torch.stack([beta[..., 0], alpha[..., 0], beta[..., 0], alpha[..., 0]])
        k = torch.stack([beta[..., 1], beta[..., 1], alpha[..., 1], alpha[..., 1]])
        cdf = _bvn_upper(-h, -k, rho)
        p = cdf[0] - cdf[1] - cdf[2] + cdf[3]
        return p.clamp(0.0, 1.0)
    points = _sobol(K - 1, n_points, seed, m.dtype, m.device)
    return _genz_qmc(alpha, beta, corr, points).clamp(0.0, 1.0)


def mvn_rectangle_probability(
    mean: object,
    cov: object,
    low: object,
    high: object,
    *,
    closed: bool = True,
    n_points: int = DEFAULT_QMC_POINTS,
    seed: int = QMC_SEED,
) -> Tensor:
    r"""Probability :math:`P(\text{low} \le x \le \text{high})` of a box, correlated Gaussian.

    :math:`x \sim \mathcal N(\text{mean}, \text{cov})` with ``mean: (..., K)``, ``cov: (..., K,
    K)`` (PSD, possibly singular); ``low, high`` broadcastable to ``(..., K)``, ``+-inf`` allowed;
    where ``low >= high`` in some coordinate the probability is 0. The correlations are taken into
    account exactly (this is not a product of marginals):

    * ``K = 1``: :math:`\Phi(\beta) - \Phi(\alpha)` with :math:`\alpha, \beta = (l, h - m)/\sigma`
      (exact to round-off).
    * ``K = 2``: inclusion--exclusion over the four corners with :func:`bivariate_normal_cdf`
      (exact, about 1e-15).
    * ``K >= 3``: Genz's separation-of-variables algorithm with variable reordering, averaged over
      a FIXED scrambled Sobol' point set of ``n_points`` points (seed ``seed``). Stated accuracy
      1e-4 for ``n_points = 4096``; the worst absolute error measured against converged
      references (2^19 points, agreeing with scipy to 1e-7) over 120 random correlated cases with
      K = 3, 4, 6 was 4e-6, the median ~1e-9. The estimate is a smooth, differentiable function
      of ``mean`` and ``cov`` because the points never change.

    ``closed`` only matters for coordinates of zero variance: their mean must lie in the closed
    interval ``[low, high]`` (``closed=True``) or in the open interval ``(low, high)``.

    Returns:
        ``(...)`` probabilities, differentiable with respect to ``mean`` and ``cov``.
    """
    m, S = _prepare_gaussian(mean, cov)
    K = m.shape[-1]
    low_t = as_tensor(low, "low", dtype=m.dtype, device=m.device)
    high_t = as_tensor(high, "high", dtype=m.dtype, device=m.device)
    for t, name in ((low_t, "low"), (high_t, "high")):
        if bool(torch.isnan(t).any()):
            raise ValueError(f"{name}: expected no NaN entries, got shape {tuple(t.shape)}")
        try:
            torch.broadcast_shapes(t.shape, m.shape)
        except RuntimeError as exc:
            raise ValueError(
                f"{name}: shape {tuple(t.shape)} does not broadcast to mean {tuple(m.shape)} "
                f"(expected (..., {K}))"
            ) from exc
    if int(n_points) < 1:
        raise ValueError(f"n_points: expected a positive integer, got {n_points!r}")
    return _rectangle_prob(
        low_t, high_t, m, S, closed=closed, n_points=int(n_points), seed=int(seed)
    )


# ------------------------------------------------------------------------------------------------
# quadratic forms (ellipsoids)
# ------------------------------------------------------------------------------------------------


def _default_ball_nodes(K: int) -> int:
    """Gauss--Legendre nodes per outer dimension of the nested rule (0: QMC for ``K >= 5``)."""
    return {1: 1, 2: 64, 3: 40, 4: 20}.get(K, 0)


def _ball_prob(eta: Tensor, M: Tensor, n_nodes: int, n_points: int, seed: int) -> Tensor:
    r"""Unchecked :math:`P(|y|^2 < 1)` for :math:`y \sim \mathcal N(\eta, M)`.

    ``eta: (..., K)``, ``M: (..., K, K)`` PSD. The unit ball is invariant under rotations, so the
    problem is solved in the eigenframe :math:`V^\top y` of ``M`` with ``V`` computed WITHOUT
    gradient (any fixed rotation gives the same probability, so the gradient is still exact, and
    no eigenvector derivative -- undefined for repeated eigenvalues -- is needed). In that frame the
    covariance :math:`M' = V^\top M V` is diagonal to round-off; its off-diagonal entries are set to
    exactly 0 in the forward pass but keep their gradient, and the lower Cholesky factor is
    :math:`C_{ii} = \sqrt{M'_{ii}}`, :math:`C_{ij} = M'_{ij}/C_{jj}` (exact to first order at a
    diagonal matrix, which is all the gradient needs). With :math:`y = \eta' + Cz`,
    :math:`z \sim \mathcal N(0, I)`, ordered by increasing variance, separation of variables gives

    .. math:: P = \int \prod_{j<K} \big[P(y_j^2 < \tau_j \mid z_{<j})\big] \,
              P(y_K^2 < \tau_K \mid z_{<K})\, du, \qquad \tau_j = 1 - \sum_{i<j} y_i^2,

    where every factor is a 1-D normal interval probability (``y_j`` must stay in the shadow
    :math:`|y_j| < \sqrt{\tau_j}` of the remaining ball) and the outer variables are drawn from
    their truncated conditionals by the inverse CDF of :math:`u_j \in (0, 1)`. The innermost
    integral (largest variance) is exact; each outer one uses ``n_nodes`` Gauss--Legendre nodes
    after :math:`u = (1 - \cos\psi)/2`, which removes the square-root behaviour at the shadow's
    edges. If ``n_nodes`` is 0 the outer integral uses a fixed scrambled Sobol' set instead.
    Coordinates of zero variance are deterministic: the strict inequality is used, so the boundary
    :math:`|y| = 1` counts as outside.
    """
    K = eta.shape[-1]
    dtype, device = eta.dtype, eta.device
    batch = eta.shape[:-1]
    with torch.no_grad():
        _, V = torch.linalg.eigh(0.5 * (M + M.transpose(-1, -2)))
    Vt = V.transpose(-1, -2)
    eta_r = (Vt @ eta[..., None])[..., 0]
    Mr = Vt @ M @ V
    Mr = 0.5 * (Mr + Mr.transpose(-1, -2))
    diag = torch.diagonal(Mr, dim1=-2, dim2=-1)
    Md = Mr - (Mr - torch.diag_embed(diag)).detach()
    random = diag > _var_floor(dtype)
    s = torch.sqrt(torch.where(random, diag, torch.ones_like(diag)))
    C = torch.tril(Md, -1) / s[..., None, :]
    if n_nodes > 0:
        u, wts = _cosine_rule(n_nodes, dtype, device)
    else:
        points = _sobol(max(K - 1, 1), n_points, seed, dtype, device)
    tau = torch.ones((*batch, 1), dtype=dtype, device=device)
    weight = torch.ones((*batch, 1), dtype=dtype, device=device)
    zs: list[Tensor] = []
    for j in range(K):
        mj = eta_r[..., j, None]
        for i in range(j):
            mj = mj + C[..., j, i, None] * zs[i]
        sj = s[..., j, None]
        rj = random[..., j, None]
        pos = tau > 0
        root = torch.where(pos, torch.sqrt(torch.where(pos, tau, torch.ones_like(tau))), 0.0)
        lo = ((-root - mj) / sj).clamp(-_BIG, _BIG)
        hi = ((root - mj) / sj).clamp(-_BIG, _BIG)
        p = _interval_prob(lo, hi)
        if j == K - 1:
            inner = torch.where(rj, p, (mj * mj < tau).to(dtype))
            return (weight * inner).sum(-1).clamp(0.0, 1.0)
        if n_nodes > 0:
            # tensor-product rule: every current node gets n_nodes children
            zj = _truncated_normal_icdf(lo[..., None], hi[..., None], p[..., None], u)
            zj = torch.where(rj[..., None], zj, 0.0)
            wj = torch.where(rj[..., None], p[..., None] * wts, wts)
            yj = mj[..., None] + torch.where(rj, sj, 0.0)[..., None] * zj
            tau = (tau[..., None] - yj * yj).flatten(-2)
            weight = (weight[..., None] * wj).flatten(-2)
            zs = [zi[..., None].expand(*zi.shape, n_nodes).flatten(-2) for zi in zs]
            zs.append(zj.flatten(-2))
        else:
            # quasi-Monte Carlo: one child per point
            zj = _truncated_normal_icdf(lo, hi, p, points[:, j])
            zj = torch.where(rj, zj, 0.0)
            yj = mj + torch.where(rj, sj, 0.0) * zj
            tau = tau - yj * yj
            weight = weight * torch.where(rj, p, 1.0) / (points.shape[0] if j == 0 else 1)
            zs.append(zj)
    raise AssertionError("unreachable")


def _quadratic_form_prob(
    delta: Tensor, S: Tensor, root: Tensor, *, n_nodes: int, n_points: int, seed: int
) -> Tensor:
    """Unchecked ``P((x - c)^T A (x - c) < 1)`` with ``delta = m - c`` and ``A = root^T root``."""
    eta = (root @ delta[..., None])[..., 0]
    M = root @ S @ root.transpose(-1, -2)
    return _ball_prob(eta, M, n_nodes, n_points, seed)


def quadratic_form_cdf(
    mean: object,
    cov: object,
    shape: object | None = None,
    threshold: float = 1.0,
    *,
    n_nodes: int | None = None,
    n_points: int = 8192,
    seed: int = QMC_SEED,
) -> Tensor:
    r"""CDF :math:`P(Q < t)` of the quadratic form :math:`Q = x^\top A x`, :math:`x \sim
    \mathcal N(\text{mean}, \text{cov})`.

    :math:`Q` has a generalised (noncentral) chi-square distribution: with :math:`y = Bx`,
    :math:`B^\top B = A` and :math:`BSB^\top = V\Lambda V^\top`,
    :math:`Q = \sum_i \lambda_i (z_i + \nu_i/\sqrt{\lambda_i})^2`, :math:`\nu = V^\top B m`. The
    CDF equals the Gaussian probability of the ball :math:`|y|^2 < t`, which is computed by
    separation of variables in the eigenframe (see :func:`_ball_prob`): for ``K = 1`` in closed
    form; for ``K = 2, 3, 4`` by nested Gauss--Legendre quadrature with ``n_nodes`` nodes per
    outer dimension (default 64, 40, 20, i.e. 64, 1600, 8000 nodes); for ``K >= 5`` by the same
    recursion averaged over ``n_points`` fixed scrambled Sobol' points. Measured worst absolute
    errors against converged references over random cases (including small covariances with the
    mean near the boundary): 8e-7 (K = 2), 2e-7 (K = 3), 3e-6 (K = 4), 1e-4 (K = 5, QMC); the
    median error is about 1e-15. The quadrature error depends slightly on the eigenframe, which
    jumps where eigenvalues of :math:`BSB^\top` are repeated; finite differences there see
    jumps of ~1e-10 (the autograd gradient itself is accurate).

    Why not Imhof's inversion formula: its integrand oscillates and decays only like
    :math:`u^{-1-K/2}` beyond :math:`u \sim 1/\lambda_{\min}`, so for the small covariances
    typical of safe control (``lambda << t``) a fixed quadrature rule cannot resolve it; the
    separation-of-variables form is bounded, non-oscillatory and exact in the degenerate limits.

    Args:
        mean: ``(..., K)``; cov: ``(..., K, K)`` PSD (possibly singular).
        shape: ``A``, ``(K, K)`` symmetric positive definite (default identity).
        threshold: ``t > 0``.
        n_nodes: Gauss--Legendre nodes per outer dimension; ``0`` forces quasi-Monte Carlo.
        n_points, seed: the Sobol' point set for ``K >= 5`` (or ``n_nodes=0``).

    Returns:
        ``(...)`` probabilities :math:`P(Q < t)`; this equals :math:`P(Q \le t)` unless ``Q`` has
        an atom at ``t`` (only possible for singular ``cov``, where the strict inequality is used).
    """
    m, S = _prepare_gaussian(mean, cov)
    K = m.shape[-1]
    if shape is None:
        A = torch.eye(K, dtype=m.dtype, device=m.device)
    else:
        A = as_tensor(shape, "shape", dtype=m.dtype, device=m.device)
    root = _shape_root(A, K)
    t = float(threshold)
    if not math.isfinite(t) or t <= 0:
        raise ValueError(f"threshold: expected a finite value > 0, got {threshold!r}")
    nodes = _default_ball_nodes(K) if n_nodes is None else int(n_nodes)
    if nodes < 0:
        raise ValueError(f"n_nodes: expected an integer >= 0, got {n_nodes!r}")
    root = root / math.sqrt(t)
    return _quadratic_form_prob(m, S, root, n_nodes=nodes, n_points=int(n_points), seed=seed)


def _shape_root(A: Tensor, K: int) -> Tensor:
    """Validate ``shape: (K, K)`` symmetric positive definite; return ``B`` with ``B^T B = A``."""
    if tuple(A.shape) != (K, K):
        raise ValueError(f"shape: expected a ({K}, {K}) matrix, got {tuple(A.shape)}")
    check_finite(A, "shape")
    scale = float(A.abs().max())
    if float((A - A.T).abs().max()) > 1e-10 * max(scale, 1e-300):
        raise ValueError(f"shape: expected a symmetric ({K}, {K}) matrix, got an asymmetric one")
    eig = torch.linalg.eigvalsh(0.5 * (A + A.T))
    if not bool(eig[0] > 1e-12 * max(float(eig.abs().max()), 1e-300)):
        raise ValueError(
            f"shape: expected a positive-definite ({K}, {K}) matrix, got smallest eigenvalue "
            f"{float(eig[0]):.3g}"
        )
    return torch.linalg.cholesky(0.5 * (A + A.T)).transpose(-1, -2)


# ------------------------------------------------------------------------------------------------
# constraints
# ------------------------------------------------------------------------------------------------


class Constraint(abc.ABC):
    r"""A state constraint :math:`g(x) \le 0` (safe) with violation probabilities.

    Subclasses implement :meth:`value` (pointwise :math:`g`) and :meth:`violation_probability`
    (:math:`P(g(x) > 0)` for :math:`x \sim \mathcal N(m, S)`); their docstrings say whether each
    method is EXACT or a BOUND. Every constraint accepts ``method="exact"`` and
    ``method="bound"``; a bound is conservative: never below the true violation probability.
    """

    @abc.abstractmethod
    def value(self, x: object) -> Tensor:
        """``g(x)`` for states ``x: (..., D)``, shape ``(...)``; ``g <= 0`` is safe."""

    def violated(self, x: object) -> Tensor:
        """Boolean ``(...)``: ``g(x) > 0`` (the boundary ``g = 0`` is safe)."""
        return self.value(x) > 0

    @abc.abstractmethod
    def violation_probability(
        self, mean: object, cov: object, *, method: str | None = None
    ) -> Tensor:
        """``P(g(x) > 0)`` for ``x ~ N(mean, cov)``, ``mean: (..., D)``, ``cov: (..., D, D)``.

        ``method``: ``"exact"`` or ``"bound"`` (conservative), ``None`` for the constraint's
        default. Returns ``(...)``, differentiable with respect to ``mean`` and ``cov``.
        """


class HalfspaceConstraint(Constraint):
    r"""Half-space constraint: safe when :math:`a^\top x \le b`, i.e. :math:`g(x) = a^\top x - b`.

    :meth:`violation_probability` is EXACT:
    :math:`P(a^\top x > b) = \Phi\big((a^\top m - b)/\sqrt{a^\top S a}\big)`; where
    :math:`a^\top S a = 0` it is the indicator :math:`a^\top m > b`. ``method="bound"`` returns
    the same exact value (trivially conservative), for a uniform interface.

    Args:
        a: ``(D,)`` normal vector, finite and non-zero.
        b: offset (finite).
    """

    def __init__(self, a: object, b: float) -> None:
        a_t = as_tensor(a, "a", dtype=torch.float64)
        if a_t.dim() != 1 or a_t.shape[0] == 0:
            raise ValueError(f"a: expected a non-empty vector (D,), got {tuple(a_t.shape)}")
        check_finite(a_t, "a")
        if not bool((a_t != 0).any()):
            raise ValueError(
                f"a: expected a non-zero normal vector, got all zeros of shape {tuple(a_t.shape)}"
            )
        b_f = float(b)
        if not math.isfinite(b_f):
            raise ValueError(f"b: expected a finite offset, got {b!r}")
        self.a = a_t
        self.b = b_f

    @property
    def state_dim(self) -> int:
        """``D``, the state dimension."""
        return int(self.a.shape[0])

    def __repr__(self) -> str:
        return f"HalfspaceConstraint(a={self.a.tolist()}, b={self.b})"

    def value(self, x: object) -> Tensor:
        """``a^T x - b`` for ``x: (..., D)``."""
        xt = _prepare_state(x, self.state_dim)
        return xt @ self.a.to(dtype=xt.dtype, device=xt.device) - self.b

    def violation_probability(
        self, mean: object, cov: object, *, method: str | None = None
    ) -> Tensor:
        """EXACT ``P(a^T x > b)``, ``mean: (..., D)``, ``cov: (..., D, D)`` -> ``(...)``.

        Both ``method="exact"`` and ``method="bound"`` give the exact value.
        """
        if method is not None:
            _check_method(method)
        m, S = _prepare_gaussian(mean, cov, self.state_dim)
        a = self.a.to(dtype=m.dtype, device=m.device)
        mu = m @ a - self.b
        var = torch.einsum("...i,...ij,...j->...", a.expand_as(m), S, a.expand_as(m))
        return _prob_positive(mu, var)


class BoxConstraint(Constraint):
    r"""Axis-aligned box on the state coordinates ``dims``.

    * ``safe_inside=True`` (state limits): safe inside the closed box
      :math:`l \le x_d \le h`; :math:`g(x) = \max_k \max(l_k - x_k, x_k - h_k)`.
    * ``safe_inside=False`` (keep-out box): unsafe strictly inside the open box;
      :math:`g(x) = \min_k \min(x_k - l_k, h_k - x_k)`, positive exactly when strictly inside.
      The two-cars crossing (unsafe when :math:`|x_1| < 1` and :math:`|x_3| < 1`) is
      ``BoxConstraint([-1, -1], [1, 1], dims=[0, 2], safe_inside=False)``.

    :meth:`violation_probability` with ``method="exact"`` (default) is EXACT: the rectangle
    probability of the correlated ``K``-dimensional marginal :math:`\mathcal N(m_d, S_{dd})`
    (:func:`mvn_rectangle_probability`; closed form for K = 1, bivariate normal CDF for K = 2,
    both to round-off; for K >= 3 a fixed-point randomised QMC estimate, stated accuracy 1e-4,
    measured worst case 4e-6). Violation is :math:`1 - P(\text{inside})` for a safe-inside box and
    :math:`P(\text{inside})` for a keep-out box.

    ``method="bound"`` is a conservative (>= exact) BOUND from the 1-D marginals only, scaled by
    the standard deviations :math:`\sigma_k = \sqrt{S_{kk}}`:

    * safe-inside, union bound: :math:`P(\exists k: x_k \notin [l_k, h_k]) \le
      \min\big(1, \sum_k [\Phi((l_k - m_k)/\sigma_k) + \Phi((m_k - h_k)/\sigma_k)]\big)`;
    * keep-out: :math:`P(\forall k: x_k \in (l_k, h_k)) \le \min_k P(x_k \in (l_k, h_k))`.

    Args:
        low, high: ``(K,)`` bounds (scalars broadcast), ``+-inf`` allowed, ``low < high``.
        dims: ``K`` distinct state indices (checked against ``D`` at call time).
        safe_inside: see above.
        method: ``"exact"`` or ``"bound"``, the default of :meth:`violation_probability`.
        n_points: Sobol' points for K >= 3.
    """

    def __init__(
        self,
        low: object,
        high: object,
        dims: Sequence[int],
        safe_inside: bool = True,
        *,
        method: str = "exact",
        n_points: int = DEFAULT_QMC_POINTS,
    ) -> None:
        self.dims = _check_dims(dims)
        K = len(self.dims)
        bounds = []
        for value, name in ((low, "low"), (high, "high")):
            t = as_tensor(value, name, dtype=torch.float64)
            if t.dim() == 0:
                t = t.expand(K)
            if t.dim() != 1 or t.shape[0] != K:
                raise ValueError(
                    f"{name}: expected shape ({K},) to match dims (length {K}), got "
                    f"{tuple(t.shape)}"
                )
            if bool(torch.isnan(t).any()):
                raise ValueError(f"{name}: expected no NaN entries, got {t.tolist()}")
            bounds.append(t.clone())
        self.low, self.high = bounds
        empty = self.low >= self.high
        if bool(empty.any()):
            bad = [self.dims[i] for i in torch.nonzero(empty).flatten().tolist()]
            raise ValueError(
                f"low, high: empty box, low >= high for state dims {bad} "
                f"(low={self.low.tolist()}, high={self.high.tolist()})"
            )
        self.safe_inside = bool(safe_inside)
        self.method = _check_method(method)
        if int(n_points) < 1:
            raise ValueError(f"n_points: expected a positive integer, got {n_points!r}")
        self.n_points = int(n_points)

    def __repr__(self) -> str:
        return (
            f"BoxConstraint(low={self.low.tolist()}, high={self.high.tolist()}, "
            f"dims={list(self.dims)}, safe_inside={self.safe_inside}, method={self.method!r})"
        )

    def _bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        return (
            self.low.to(dtype=like.dtype, device=like.device),
            self.high.to(dtype=like.dtype, device=like.device),
        )

    def value(self, x: object) -> Tensor:
        """``g(x)`` for ``x: (..., D)`` (see the class docstring), shape ``(...)``."""
        xt = _prepare_state(x, None, self.dims)
        xd = xt[..., list(self.dims)]
        low, high = self._bounds(xt)
        if self.safe_inside:
            return torch.maximum(low - xd, xd - high).amax(-1)
        return torch.minimum(xd - low, high - xd).amin(-1)

    def violation_probability(
        self, mean: object, cov: object, *, method: str | None = None
    ) -> Tensor:
        """Violation probability (EXACT by default, ``method="bound"`` for the conservative bound).

        ``mean: (..., D)``, ``cov: (..., D, D)`` -> ``(...)``.
        """
        method = self.method if method is None else _check_method(method)
        m_full, S_full = _prepare_gaussian(mean, cov)
        _check_dims_in_range(self.dims, m_full.shape[-1], "mean", tuple(m_full.shape))
        m, S = _marginal(m_full, S_full, self.dims)
        low, high = self._bounds(m)
        closed = self.safe_inside
        if method == "bound":
            var = torch.diagonal(S, dim1=-2, dim2=-1)
            alpha, beta, _, _ = _standardise_bounds(low, high, m, var, closed)
            if self.safe_inside:
                outside = torch.special.ndtr(alpha) + torch.special.ndtr(-beta)
                return outside.sum(-1).clamp(0.0, 1.0)
            return _interval_prob(alpha, beta).amin(-1)
        if len(self.dims) == 1 and self.safe_inside:
            var = torch.diagonal(S, dim1=-2, dim2=-1)
            alpha, beta, _, _ = _standardise_bounds(low, high, m, var, closed)
            return (torch.special.ndtr(alpha) + torch.special.ndtr(-beta))[..., 0].clamp(0, 1)
        inside = _rectangle_prob(
            low, high, m, S, closed=closed, n_points=self.n_points, seed=QMC_SEED
        )
        return 1.0 - inside if self.safe_inside else inside


class EllipsoidObstacle(Constraint):
    r"""Ellipsoidal obstacle on the coordinates ``dims``: keep out of
    :math:`\{x : q(x) < 1\}`, :math:`q(x) = (x_d - c)^\top A (x_d - c)`.

    :math:`g(x) = 1 - q(x)`: positive strictly inside, the boundary :math:`q = 1` is safe. A
    circle (ball) of radius :math:`r` is :math:`A = I/r^2`.

    :meth:`violation_probability` with ``method="exact"`` (default) computes :math:`P(q(x) < 1)`,
    the CDF of a generalised noncentral chi-square, by :func:`quadratic_form_cdf`: EXACT in closed
    form for K = 1; nested Gauss--Legendre quadrature for K = 2, 3, 4 (worst absolute error
    measured 1e-6 for K = 2, 3 and 3e-6 for K = 4, typically ~1e-15); fixed-point quasi-Monte
    Carlo for K >= 5 (about 1e-4). Differentiable; singular covariances (including 0) are handled
    exactly.

    ``method="bound"`` is a cheap conservative (>= exact) BOUND: the minimum over slabs that
    contain the ellipsoid of the (exact, 1-D normal) probability of the slab. Used slabs: the K
    principal slabs :math:`|u_i^\top (x_d - c)| < 1/\sqrt{\alpha_i}` (:math:`A = U\,
    \mathrm{diag}(\alpha)\,U^\top`) and the slab normal to :math:`n = A(m_d - c)`,
    :math:`|n^\top (x_d - c)| < \sqrt{n^\top A^{-1} n}`. Proof: for :math:`q(x) < 1`,
    :math:`|u_i^\top (x_d - c)| = \alpha_i^{-1/2} |u_i^\top A^{1/2}(x_d - c)| \le
    \alpha_i^{-1/2} q(x)^{1/2} < \alpha_i^{-1/2}` and, by Cauchy--Schwarz in the
    :math:`A`-inner product, :math:`|n^\top (x_d - c)| = |\langle m_d - c, x_d - c\rangle_A| \le
    \sqrt{q(m)}\sqrt{q(x)} < \sqrt{n^\top A^{-1} n}`. So the ellipsoid lies inside every slab and
    :math:`P(\text{inside}) \le \min_{\text{slabs}} P(\text{slab})`.

    Args:
        center: ``(K,)``.
        shape: ``(K, K)`` symmetric positive definite ``A``.
        dims: ``K`` distinct state indices (checked against ``D`` at call time).
        method: ``"exact"`` or ``"bound"``, the default of :meth:`violation_probability`.
        n_nodes, n_points: quadrature nodes per outer dimension / Sobol' points (K >= 5).
    """

    def __init__(
        self,
        center: object,
        shape: object,
        dims: Sequence[int],
        *,
        method: str = "exact",
        n_nodes: int | None = None,
        n_points: int = 8192,
    ) -> None:
        self.dims = _check_dims(dims)
        K = len(self.dims)
        c = as_tensor(center, "center", dtype=torch.float64)
        if tuple(c.shape) != (K,):
            raise ValueError(
                f"center: expected shape ({K},) to match dims (length {K}), got {tuple(c.shape)}"
            )
        check_finite(c, "center")
        A = as_tensor(shape, "shape", dtype=torch.float64)
        self._root = _shape_root(A, K)
        self.center = c.clone()
        self.shape = 0.5 * (A + A.T)
        self._axes_eig, self._axes = torch.linalg.eigh(self.shape)
        self.method = _check_method(method)
        self.n_nodes = _default_ball_nodes(K) if n_nodes is None else int(n_nodes)
        if self.n_nodes < 0:
            raise ValueError(f"n_nodes: expected an integer >= 0, got {n_nodes!r}")
        if int(n_points) < 1:
            raise ValueError(f"n_points: expected a positive integer, got {n_points!r}")
        self.n_points = int(n_points)

    @classmethod
    def circle(
        cls, center: Sequence[float], radius: float, dims: Sequence[int], **kwargs: object
    ) -> EllipsoidObstacle:
        """A ball of radius ``radius`` (``shape = I / radius^2``)."""
        r = float(radius)
        if not math.isfinite(r) or r <= 0:
            raise ValueError(f"radius: expected a finite value > 0, got {radius!r}")
        K = len(_check_dims(dims))
        return cls(center, torch.eye(K, dtype=torch.float64) / r**2, dims, **kwargs)

    def __repr__(self) -> str:
        return (
            f"EllipsoidObstacle(center={self.center.tolist()}, shape={self.shape.tolist()}, "
            f"dims={list(self.dims)}, method={self.method!r})"
        )

    def value(self, x: object) -> Tensor:
        """``1 - (x_d - c)^T A (x_d - c)`` for ``x: (..., D)``, shape ``(...)``."""
        xt = _prepare_state(x, None, self.dims)
        diff = xt[..., list(self.dims)] - self.center.to(dtype=xt.dtype, device=xt.device)
        A = self.shape.to(dtype=xt.dtype, device=xt.device)
        return 1.0 - torch.einsum("...i,ij,...j->...", diff, A, diff)

    def violation_probability(
        self, mean: object, cov: object, *, method: str | None = None
    ) -> Tensor:
        """``P(q(x) < 1)`` (default ``method="exact"``; ``"bound"`` for the slab bound).

        ``mean: (..., D)``, ``cov: (..., D, D)`` -> ``(...)``.
        """
        method = self.method if method is None else _check_method(method)
        m_full, S_full = _prepare_gaussian(mean, cov)
        _check_dims_in_range(self.dims, m_full.shape[-1], "mean", tuple(m_full.shape))
        m, S = _marginal(m_full, S_full, self.dims)
        delta = m - self.center.to(dtype=m.dtype, device=m.device)
        if method == "exact":
            root = self._root.to(dtype=m.dtype, device=m.device)
            return _quadratic_form_prob(
                delta, S, root, n_nodes=self.n_nodes, n_points=self.n_points, seed=QMC_SEED
            )
        A = self.shape.to(dtype=m.dtype, device=m.device)
        U = self._axes.to(dtype=m.dtype, device=m.device)
        half = self._axes_eig.to(dtype=m.dtype, device=m.device).rsqrt()
        # principal slabs: s_i = u_i^T (x_d - c) ~ N(u_i^T delta, u_i^T S u_i), |s_i| < half_i
        mu = delta @ U
        var = torch.einsum("ki,...kl,li->...i", U, S, U)
        p_axes = _slab_prob(mu, var, half)
        # slab normal to n = A delta, half-width sqrt(n^T A^-1 n) = sqrt(q), q = delta^T A delta;
        # scaled by 1/sqrt(q): s = n^T (x_d - c) / sqrt(q) ~ N(sqrt(q), n^T S n / q), |s| < 1
        n = delta @ A
        q = (n * delta).sum(-1)
        has_dir = q > _var_floor(m.dtype)
        q_safe = torch.where(has_dir, q, torch.ones_like(q))
        var_n = torch.einsum("...k,...kl,...l->...", n, S, n) / q_safe
        p_dir = _slab_prob(torch.sqrt(q_safe), var_n, torch.ones_like(q_safe))
        p_dir = torch.where(has_dir, p_dir, torch.ones_like(p_dir))
        return torch.minimum(p_axes.amin(-1), p_dir)


def _slab_prob(mu: Tensor, var: Tensor, half: Tensor) -> Tensor:
    """``P(|s| < half)`` for ``s ~ N(mu, var)`` (indicator where ``var`` is zero)."""
    half = half.expand_as(mu)
    alpha, beta, _, _ = _standardise_bounds(-half, half, mu, var, closed=False)
    return _interval_prob(alpha, beta)
