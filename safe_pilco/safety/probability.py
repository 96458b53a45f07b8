r"""Gaussian probability numerics: the probabilities behind the constraints' violation risks.

Pure functions of tensors, differentiable by torch autograd with respect to every floating input
(means, covariances, bounds), so that the probabilities can serve as penalties or chance
constraints in policy search. The constraint classes of :mod:`safe_pilco.safety.constraints` are
thin layers over them.

Shapes and dtypes
-----------------
``mean: (..., K)``, ``cov: (..., K, K)``; batch dimensions come first and broadcast between
``mean`` and ``cov``; results have the broadcast batch shape ``(...)``. Inputs that are not
floating tensors become float64; otherwise the dtype (promoted between ``mean`` and ``cov``) and
the device of ``mean`` are kept.

Singular covariances
--------------------
Covariances may be singular, including ``cov = 0``. A variance below a tiny floor
(:func:`variance_floor`: :math:`\sqrt{\text{tiny}}`, about ``1.5e-154`` in float64 and
``1.1e-19`` in float32) is treated as exactly zero; the corresponding coordinate is then
deterministic and a probability becomes an indicator of the mean. No NaN is produced in values or
gradients.

Contents
--------
* :func:`bivariate_normal_cdf` -- :math:`P(X \le h, Y \le k)` for a standard bivariate normal
  with correlation :math:`\rho` (Drezner--Wesolowsky/Genz Gauss--Legendre formulas, ~1e-15).
* :func:`mvn_rectangle_probability` -- :math:`P(\text{low} \le x \le \text{high})` for a correlated
  Gaussian (exact formulas for K <= 2, Genz's separation of variables with a fixed scrambled Sobol'
  point set for K >= 3).
* :func:`quadratic_form_cdf` -- :math:`P(x^\top A x < t)` for a Gaussian :math:`x` (a generalised
  noncentral chi-square CDF) by nested Gauss--Legendre quadrature in the Gaussian's eigenframe.
* The building blocks the constraints share: :func:`prepare_gaussian` (validation and
  broadcasting), :func:`normal_interval_probability`, :func:`positive_probability`,
  :func:`slab_probability`, :func:`standardise_bounds`, and the unchecked cores
  :func:`rectangle_probability` and :func:`ellipsoid_probability` of the two checked functions.

Length: this module is longer than the project's ~500-line guide on purpose. The three
probabilities share the standardisation of bounds, the truncated-normal inverse CDF and the
quadrature and Sobol' rules; split over several modules, those private building blocks would
become cross-module imports, and each formula is documented next to its code.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from .._validation import as_tensor, check_finite, check_gaussian, check_last_dims

__all__ = [
    "DEFAULT_QMC_POINTS",
    "QMC_SEED",
    "as_float_tensor",
    "bivariate_normal_cdf",
    "default_ball_nodes",
    "ellipsoid_probability",
    "mvn_rectangle_probability",
    "normal_interval_probability",
    "positive_probability",
    "prepare_gaussian",
    "quadratic_form_cdf",
    "rectangle_probability",
    "shape_root",
    "slab_probability",
    "standardise_bounds",
    "variance_floor",
]

#: Standardised bound used in place of +-inf (Phi(-50) underflows to exactly 0 in float64).
_BIG = 50.0
#: Gauss--Legendre nodes of the bivariate normal formulas (Genz uses at most 20).
_BVN_NODES = 20
_SQRT_2PI = math.sqrt(2.0 * math.pi)

#: Default Sobol' points of the K >= 3 box probability (stated accuracy 1e-4, measured 4e-6).
DEFAULT_QMC_POINTS = 4096
#: Seed of the fixed scrambled Sobol' point set (fixed points keep the estimate differentiable).
QMC_SEED = 20240531


# ------------------------------------------------------------------------------------------------
# building blocks (shared with the constraints) and the quadrature and Sobol' rules
# ------------------------------------------------------------------------------------------------


def as_float_tensor(value: object, name: str) -> Tensor:
    """``value`` as a tensor; Python numbers, lists and non-floating arrays become float64.

    Like :func:`safe_pilco._validation.as_tensor` (which raises a :class:`ValueError` naming
    ``name`` for non-numeric input), but the default dtype is float64 rather than torch's
    float32. Tensors and floating numpy arrays keep their dtype.

    Example:
        >>> as_float_tensor([1, 2], "x").dtype
        torch.float64
        >>> as_float_tensor(torch.zeros(2, dtype=torch.float32), "x").dtype
        torch.float32
    """
    if isinstance(value, Tensor) or (
        isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating)
    ):
        return as_tensor(value, name)
    return as_tensor(value, name, dtype=torch.float64)


def variance_floor(dtype: torch.dtype) -> float:
    r"""The variance floor :math:`\sqrt{\text{tiny}}` of ``dtype``.

    Variances at or below it are treated as exactly zero: the coordinate is deterministic.

    Example:
        >>> f"{variance_floor(torch.float64):.3g}", f"{variance_floor(torch.float32):.3g}"
        ('1.49e-154', '1.08e-19')
    """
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


def normal_interval_probability(lo: Tensor, hi: Tensor) -> Tensor:
    r"""Standard normal :math:`P(lo < Z < hi) = \Phi(hi) - \Phi(lo)` (0 where ``lo >= hi``).

    ``lo, hi``: broadcastable tensors; the result has their broadcast shape. Evaluated on the side
    of zero where both CDF values are small, so that intervals in the upper tail keep their
    accuracy. Arguments must be finite (use ``+-50`` for infinity: :math:`\Phi(-50)` is exactly 0
    in float64).

    Example:
        >>> lo = torch.tensor([-1.0, 3.0, 2.0], dtype=torch.float64)
        >>> hi = torch.tensor([1.0, 4.0, 1.0], dtype=torch.float64)
        >>> [f"{p:.4g}" for p in normal_interval_probability(lo, hi).tolist()]
        ['0.6827', '0.001318', '0']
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


def positive_probability(mu: Tensor, var: Tensor) -> Tensor:
    r""":math:`P(y > 0) = \Phi(\mu / \sqrt{v})` for :math:`y \sim \mathcal N(\mu, v)`.

    ``mu, var: (...)`` (one shape); returns ``(...)``. Where ``var`` is (numerically) zero the
    result is the indicator of :math:`\mu > 0`, so that ``mu = 0`` (the boundary) gives 0.

    Example:
        >>> mu, var = torch.tensor([0.0, 1.0, 1.0, 0.0]), torch.tensor([1.0, 1.0, 0.0, 0.0])
        >>> [round(p, 4) for p in positive_probability(mu, var).tolist()]
        [0.5, 0.8413, 1.0, 0.0]
    """
    random = var > variance_floor(var.dtype)
    sd = torch.sqrt(torch.where(random, var, torch.ones_like(var)))
    p = torch.special.ndtr((mu / sd).clamp(-_BIG, _BIG))
    return torch.where(random, p, (mu > 0).to(mu.dtype))


def slab_probability(mu: Tensor, var: Tensor, half: Tensor) -> Tensor:
    r""":math:`P(|s| < h)` for :math:`s \sim \mathcal N(\mu, v)`, an open slab of half-width :math:`h`.

    :math:`P = \Phi((h - \mu)/\sigma) - \Phi((-h - \mu)/\sigma)`; where ``var`` is zero, the
    indicator of :math:`|\mu| < h`. ``mu, var: (..., K)``; ``half`` broadcastable to ``mu``'s shape
    (e.g. ``(K,)``); returns ``(..., K)``.

    Example:
        >>> p = slab_probability(torch.tensor([0.0, 2.0]), torch.tensor([1.0, 0.0]), torch.tensor(1.96))
        >>> [round(v, 4) for v in p.tolist()]
        [0.95, 0.0]
    """
    half = half.expand_as(mu)
    alpha, beta, _, _ = standardise_bounds(-half, half, mu, var, closed=False)
    return normal_interval_probability(alpha, beta)


def standardise_bounds(
    low: Tensor, high: Tensor, m: Tensor, var: Tensor, closed: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    r"""Standardised bounds :math:`\alpha = (l - m)/\sigma`, :math:`\beta = (h - m)/\sigma`.

    ``low, high`` broadcast against ``m, var: (..., K)``; infinities become :math:`\mp` ``_BIG``
    and all values are clipped to ``[-_BIG, _BIG]`` (gradients stay finite). Deterministic
    coordinates (variance below the floor) get ``(-_BIG, _BIG)`` if the mean lies in the interval
    (closed interval if ``closed``, open otherwise) and the empty interval ``(_BIG, _BIG)``
    otherwise. Returns ``alpha, beta, random, sd``, each ``(..., K)``, with ``random`` the mask of
    coordinates of positive variance and ``sd = 1`` in deterministic coordinates.

    Example:
        >>> m, var = torch.zeros(2, dtype=torch.float64), torch.tensor([4.0, 0.0], dtype=torch.float64)
        >>> low = torch.tensor([-1.0, -math.inf], dtype=torch.float64)
        >>> alpha, beta, random, sd = standardise_bounds(low, torch.ones(2, dtype=torch.float64), m, var, True)
        >>> alpha.tolist(), beta.tolist(), random.tolist(), sd.tolist()
        ([-0.5, -50.0], [0.5, 50.0], [True, False], [2.0, 1.0])
    """
    random = var > variance_floor(var.dtype)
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


def prepare_gaussian(mean: object, cov: object, dim: int | None = None) -> tuple[Tensor, Tensor]:
    r"""Convert, validate and broadcast a Gaussian ``mean: (..., D)``, ``cov: (..., D, D)``.

    ``dim``: the expected ``D`` (``None``: read from ``mean``, which must be non-empty). Both are
    promoted to one floating dtype (float64 unless given as floating tensors or arrays) on
    ``mean``'s device; the covariance is symmetrised, :math:`\tfrac12 (S + S^\top)`, so that its
    gradients are symmetric; both are expanded to the broadcast batch shape. Raises
    :class:`ValueError` naming ``mean`` or ``cov`` for wrong shapes, non-finite entries, batch
    shapes that do not broadcast, or a covariance that is not symmetric positive semi-definite.

    Example:
        >>> m, S = prepare_gaussian([0.0, 1.0], torch.eye(2).expand(3, 2, 2))
        >>> tuple(m.shape), tuple(S.shape), m.dtype
        ((3, 2), (3, 2, 2), torch.float64)
    """
    mean_t = as_float_tensor(mean, "mean")
    cov_t = as_float_tensor(cov, "cov")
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
    l_neg = normal_interval_probability(h, kk) + integral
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

    Example:
        >>> # the orthant P(X <= 0, Y <= 0) = 1/4 + asin(rho) / (2 pi), = 1/3 at rho = 1/2
        >>> round(float(bivariate_normal_cdf(0.0, 0.0, 0.5)), 12)
        0.333333333333
        >>> [round(p, 6) for p in bivariate_normal_cdf([0.0, math.inf], 1.0, 0.0).tolist()]
        [0.420672, 0.841345]
    """
    h_t = as_float_tensor(h, "h")
    k_t = as_float_tensor(k, "k")
    r_t = as_float_tensor(rho, "rho")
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
        order = torch.argsort(normal_interval_probability(alpha, beta), dim=-1)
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
        p = normal_interval_probability(lo, hi)
        f = p if f is None else f * p
        if i < K - 1:
            ys.append(_truncated_normal_icdf(lo, hi, p, points[:, i]))
    assert f is not None
    return f.expand(*alpha.shape[:-1], points.shape[0]).mean(-1)


def rectangle_probability(
    low: Tensor,
    high: Tensor,
    m: Tensor,
    S: Tensor,
    *,
    closed: bool,
    n_points: int,
    seed: int,
) -> Tensor:
    r"""The unchecked core of :func:`mvn_rectangle_probability`: :math:`P(l \le x \le h)`.

    ``m: (..., K)`` and ``S: (..., K, K)`` as returned by :func:`prepare_gaussian`; ``low, high``:
    tensors of ``m``'s dtype and device broadcastable to ``(..., K)``, ``+-inf`` allowed; returns
    ``(...)``. Nothing is validated: use it only on checked inputs (the constraints check theirs
    once, at construction and in :func:`prepare_gaussian`). The formulas by ``K`` are those of
    :func:`mvn_rectangle_probability`.

    Example:
        >>> m, S = prepare_gaussian([0.0, 0.0], [[1.0, 0.5], [0.5, 1.0]])
        >>> low, high = torch.full((2,), -math.inf, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
        >>> p = rectangle_probability(low, high, m, S, closed=True, n_points=DEFAULT_QMC_POINTS, seed=QMC_SEED)
        >>> round(float(p), 12)  # the orthant: 1/4 + asin(1/2) / (2 pi)
        0.333333333333
    """
    K = m.shape[-1]
    var = torch.diagonal(S, dim1=-2, dim2=-1)
    alpha, beta, random, sd = standardise_bounds(low, high, m, var, closed)
    if K == 1:
        return normal_interval_probability(alpha[..., 0], beta[..., 0])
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

    Example:
        >>> cov = [[1.0, 0.5, 0.5], [0.5, 1.0, 0.5], [0.5, 0.5, 1.0]]
        >>> # the orthant x <= 0 of an equicorrelated (rho = 1/2) Gaussian: exactly 1/4
        >>> round(float(mvn_rectangle_probability([0.0, 0.0, 0.0], cov, -math.inf, 0.0)), 4)
        0.25
        >>> round(float(mvn_rectangle_probability([0.0], [[1.0]], -1.0, 1.0)), 6)
        0.682689
    """
    m, S = prepare_gaussian(mean, cov)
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
    return rectangle_probability(
        low_t, high_t, m, S, closed=closed, n_points=int(n_points), seed=int(seed)
    )


# ------------------------------------------------------------------------------------------------
# quadratic forms (ellipsoids)
# ------------------------------------------------------------------------------------------------


def default_ball_nodes(K: int) -> int:
    """Gauss--Legendre nodes per outer dimension of the nested rule (0: QMC for ``K >= 5``).

    The rule of :func:`quadratic_form_cdf` uses ``n ** (K - 1)`` nodes in dimension ``K`` (the
    innermost integral is exact).

    Example:
        >>> [default_ball_nodes(K) for K in range(1, 6)]
        [1, 64, 40, 20, 0]
    """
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
    random = diag > variance_floor(dtype)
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
        p = normal_interval_probability(lo, hi)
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


def ellipsoid_probability(
    delta: Tensor, S: Tensor, root: Tensor, *, n_nodes: int, n_points: int, seed: int
) -> Tensor:
    r"""The unchecked core of :func:`quadratic_form_cdf`: :math:`P\big((x - c)^\top A (x - c) < 1\big)`.

    :math:`x \sim \mathcal N(m, S)`; ``delta = m - c: (..., K)``, ``S: (..., K, K)`` as returned
    by :func:`prepare_gaussian`, ``root: (K, K)`` with :math:`B^\top B = A` (e.g.
    :func:`shape_root`); returns ``(...)``. With :math:`y = B(x - c) \sim \mathcal N(B\delta,
    BSB^\top)` this is the probability of the unit ball :math:`|y|^2 < 1`, computed by separation
    of variables in the eigenframe (``n_nodes`` Gauss--Legendre nodes per outer dimension, or
    ``n_points`` Sobol' points of seed ``seed`` when ``n_nodes`` is 0). Nothing is validated.

    Example:
        >>> m, S = prepare_gaussian([0.0], [[1.0]])
        >>> root = torch.ones(1, 1, dtype=torch.float64)
        >>> round(float(ellipsoid_probability(m, S, root, n_nodes=1, n_points=1, seed=0)), 6)
        0.682689
    """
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

    Example:
        >>> # |x|^2 of a standard 2-D normal is chi-square(2): P(|x|^2 < t) = 1 - exp(-t / 2)
        >>> p = quadratic_form_cdf([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], threshold=1.0)
        >>> round(float(p), 12), round(1 - math.exp(-0.5), 12)
        (0.393469340287, 0.393469340287)
    """
    m, S = prepare_gaussian(mean, cov)
    K = m.shape[-1]
    if shape is None:
        A = torch.eye(K, dtype=m.dtype, device=m.device)
    else:
        A = as_tensor(shape, "shape", dtype=m.dtype, device=m.device)
    root = shape_root(A, K)
    t = float(threshold)
    if not math.isfinite(t) or t <= 0:
        raise ValueError(f"threshold: expected a finite value > 0, got {threshold!r}")
    nodes = default_ball_nodes(K) if n_nodes is None else int(n_nodes)
    if nodes < 0:
        raise ValueError(f"n_nodes: expected an integer >= 0, got {n_nodes!r}")
    root = root / math.sqrt(t)
    return ellipsoid_probability(m, S, root, n_nodes=nodes, n_points=int(n_points), seed=seed)


def shape_root(A: Tensor, K: int) -> Tensor:
    r"""Validate ``A: (K, K)`` (the argument ``shape``) and return :math:`B` with :math:`B^\top B = A`.

    ``A`` must be finite, symmetric (to 1e-10 relative) and positive definite; otherwise a
    :class:`ValueError` naming ``shape`` is raised. :math:`B = L^\top` for the Cholesky factor
    :math:`L` of :math:`\tfrac12 (A + A^\top)`.

    Example:
        >>> shape_root(torch.tensor([[4.0, 0.0], [0.0, 1.0]]), 2).tolist()
        [[2.0, 0.0], [0.0, 1.0]]
    """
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
