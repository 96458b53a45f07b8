r"""State constraints with differentiable violation probabilities under a Gaussian state.

Sign convention (the one used by the whole project)
---------------------------------------------------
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
(:func:`~safe_pilco.safety.probability.variance_floor`, about ``1.5e-154`` in float64, in the
units of the state, or of the ellipsoid's whitened frame for :class:`EllipsoidObstacle`) is
treated as exactly zero; the corresponding coordinate is then deterministic and the probability
becomes the indicator of the mean violating, with the boundary counted as safe (``g(m) = 0``
gives probability 0). No NaN is produced in values or gradients.

Contents
--------
:class:`Constraint` (the interface; its :meth:`~Constraint.violation_probability` validates the
Gaussian once for every subclass) and the constraints :class:`HalfspaceConstraint`,
:class:`BoxConstraint` and :class:`EllipsoidObstacle`. The Gaussian probabilities they use
(bivariate normal CDF, rectangle and quadratic-form probabilities) are the pure functions of
:mod:`safe_pilco.safety.probability`.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from .._validation import as_tensor, check_finite, check_last_dims
from .probability import (
    DEFAULT_QMC_POINTS,
    QMC_SEED,
    as_float_tensor,
    default_ball_nodes,
    ellipsoid_probability,
    normal_interval_probability,
    positive_probability,
    prepare_gaussian,
    rectangle_probability,
    shape_root,
    slab_probability,
    standardise_bounds,
    variance_floor,
)

__all__ = ["BoxConstraint", "Constraint", "EllipsoidObstacle", "HalfspaceConstraint"]

_METHODS = ("exact", "bound")


# ------------------------------------------------------------------------------------------------
# argument checks
# ------------------------------------------------------------------------------------------------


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
    xt = as_float_tensor(x, "x")
    if dim is None:
        check_last_dims(xt, "x", (None,), "(..., D)")
    else:
        check_last_dims(xt, "x", (dim,), f"(..., {dim})")
    check_finite(xt, "x")
    if dims is not None:
        _check_dims_in_range(dims, xt.shape[-1], "x", tuple(xt.shape))
    return xt


# ------------------------------------------------------------------------------------------------
# constraints
# ------------------------------------------------------------------------------------------------


class Constraint(abc.ABC):
    r"""A state constraint :math:`g(x) \le 0` (safe) with violation probabilities.

    :meth:`violation_probability` is written once, here: it resolves ``method``, validates and
    broadcasts the Gaussian (:func:`~safe_pilco.safety.probability.prepare_gaussian`), keeps the
    coordinates the constraint reads (:meth:`_gaussian`: by default the marginal on ``dims``) and
    hands that Gaussian to the subclass's :meth:`_violation_probability`. Subclasses implement
    :meth:`value` (pointwise :math:`g`) and :meth:`_violation_probability`; their docstrings say
    whether each method is EXACT or a BOUND. Every constraint accepts ``method="exact"`` and
    ``method="bound"``; a bound is conservative: never below the true violation probability.

    Attributes:
        method: the default ``method`` of :meth:`violation_probability` (``"exact"`` unless a
            subclass's constructor sets it).
        dims: the state coordinates ``g`` reads, for constraints on a subset of the state (set by
            the subclass; a constraint on the whole state overrides :meth:`_gaussian` instead).

    Example:
        >>> class Above(Constraint):  # safe when x_0 <= 1 (the same as a HalfspaceConstraint)
        ...     dims = (0,)
        ...     def value(self, x):
        ...         return torch.as_tensor(x)[..., 0] - 1.0
        ...     def _violation_probability(self, m, S, method):
        ...         return torch.special.ndtr((m[..., 0] - 1.0) / S[..., 0, 0].sqrt())
        >>> c = Above()
        >>> c.violated(torch.tensor([[0.5, 9.0], [1.5, 9.0]])).tolist()
        [False, True]
        >>> round(float(c.violation_probability([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]])), 4)
        0.1587
    """

    method: str = "exact"
    dims: tuple[int, ...]

    @abc.abstractmethod
    def value(self, x: object) -> Tensor:
        """``g(x)`` for states ``x: (..., D)``, shape ``(...)``; ``g <= 0`` is safe."""

    def violated(self, x: object) -> Tensor:
        """Boolean ``(...)``: ``g(x) > 0`` (the boundary ``g = 0`` is safe)."""
        return self.value(x) > 0

    def violation_probability(
        self, mean: object, cov: object, *, method: str | None = None
    ) -> Tensor:
        """``P(g(x) > 0)`` for ``x ~ N(mean, cov)``, ``mean: (..., D)``, ``cov: (..., D, D)``.

        ``method``: ``"exact"`` or ``"bound"`` (conservative), ``None`` for the constraint's
        default (:attr:`method`). Returns ``(...)``, differentiable with respect to ``mean`` and
        ``cov``. Raises :class:`ValueError` naming the argument for an unknown ``method``, a
        malformed Gaussian, or ``dims`` outside the state.
        """
        method = self.method if method is None else _check_method(method)
        m, S = self._gaussian(mean, cov)
        return self._violation_probability(m, S, method)

    def _gaussian(self, mean: object, cov: object) -> tuple[Tensor, Tensor]:
        """The validated Gaussian on the coordinates read: ``(..., K)``, ``(..., K, K)``.

        By default the marginal on :attr:`dims` of a state of any dimension ``D > max(dims)``.
        """
        m, S = prepare_gaussian(mean, cov)
        _check_dims_in_range(self.dims, m.shape[-1], "mean", tuple(m.shape))
        return _marginal(m, S, self.dims)

    @abc.abstractmethod
    def _violation_probability(self, m: Tensor, S: Tensor, method: str) -> Tensor:
        """``P(g(x) > 0)`` from ``m, S`` of :meth:`_gaussian` and a checked ``method``."""


class HalfspaceConstraint(Constraint):
    r"""Half-space constraint: safe when :math:`a^\top x \le b`, i.e. :math:`g(x) = a^\top x - b`.

    :meth:`violation_probability` is EXACT:
    :math:`P(a^\top x > b) = \Phi\big((a^\top m - b)/\sqrt{a^\top S a}\big)`; where
    :math:`a^\top S a = 0` it is the indicator :math:`a^\top m > b`. ``method="bound"`` returns
    the same exact value (trivially conservative), for a uniform interface.

    Args:
        a: ``(D,)`` normal vector, finite and non-zero.
        b: offset (finite).

    Example:
        >>> c = HalfspaceConstraint([1.0, 0.0], 1.0)  # safe when x_0 <= 1
        >>> c.value([[0.5, 3.0], [1.5, 3.0]]).tolist()
        [-0.5, 0.5]
        >>> round(float(c.violation_probability([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]])), 6)  # Phi(-1)
        0.158655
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

    def _gaussian(self, mean: object, cov: object) -> tuple[Tensor, Tensor]:
        """The whole state: ``mean: (..., D)``, ``cov: (..., D, D)`` with ``D = state_dim``."""
        return prepare_gaussian(mean, cov, self.state_dim)

    def _violation_probability(self, m: Tensor, S: Tensor, method: str) -> Tensor:
        """EXACT ``P(a^T x > b)``; ``method="exact"`` and ``method="bound"`` give the same value."""
        a = self.a.to(dtype=m.dtype, device=m.device)
        mu = m @ a - self.b
        var = torch.einsum("...i,...ij,...j->...", a.expand_as(m), S, a.expand_as(m))
        return positive_probability(mu, var)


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

    Example:
        >>> crossing = BoxConstraint([-1, -1], [1, 1], dims=[0, 2], safe_inside=False)
        >>> crossing.violated([[0.0, 5.0, 0.5, 0.0], [0.0, 5.0, 1.5, 0.0]]).tolist()
        [True, False]
        >>> mean, cov = torch.zeros(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
        >>> round(float(crossing.violation_probability(mean, cov)), 6)  # 0.682689 ** 2
        0.466065
        >>> round(float(crossing.violation_probability(mean, cov, method="bound")), 6)
        0.682689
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

    def _violation_probability(self, m: Tensor, S: Tensor, method: str) -> Tensor:
        """EXACT (``method="exact"``) or the conservative BOUND on the marginal ``(..., K)``."""
        low, high = self._bounds(m)
        closed = self.safe_inside
        if method == "bound":
            var = torch.diagonal(S, dim1=-2, dim2=-1)
            alpha, beta, _, _ = standardise_bounds(low, high, m, var, closed)
            if self.safe_inside:
                outside = torch.special.ndtr(alpha) + torch.special.ndtr(-beta)
                return outside.sum(-1).clamp(0.0, 1.0)
            return normal_interval_probability(alpha, beta).amin(-1)
        if len(self.dims) == 1 and self.safe_inside:
            var = torch.diagonal(S, dim1=-2, dim2=-1)
            alpha, beta, _, _ = standardise_bounds(low, high, m, var, closed)
            return (torch.special.ndtr(alpha) + torch.special.ndtr(-beta))[..., 0].clamp(0, 1)
        inside = rectangle_probability(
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

    Example:
        >>> obstacle = EllipsoidObstacle.circle([2.0, 2.0], 0.8, dims=[0, 1])
        >>> obstacle.violated([[2.0, 2.5], [2.0, 2.9]]).tolist()
        [True, False]
        >>> # a standard normal centred on the circle: P(|x - c|^2 < r^2) = 1 - exp(-r^2 / 2)
        >>> p = obstacle.violation_probability([2.0, 2.0], [[1.0, 0.0], [0.0, 1.0]])
        >>> round(float(p), 9), round(1 - math.exp(-0.32), 9)
        (0.273850963, 0.273850963)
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
        self._root = shape_root(A, K)
        self.center = c.clone()
        self.shape = 0.5 * (A + A.T)
        self._axes_eig, self._axes = torch.linalg.eigh(self.shape)
        self.method = _check_method(method)
        self.n_nodes = default_ball_nodes(K) if n_nodes is None else int(n_nodes)
        if self.n_nodes < 0:
            raise ValueError(f"n_nodes: expected an integer >= 0, got {n_nodes!r}")
        if int(n_points) < 1:
            raise ValueError(f"n_points: expected a positive integer, got {n_points!r}")
        self.n_points = int(n_points)

    @classmethod
    def circle(
        cls, center: Sequence[float], radius: float, dims: Sequence[int], **kwargs: object
    ) -> EllipsoidObstacle:
        """A ball of radius ``radius`` (``shape = I / radius^2``) centred at ``center: (K,)``.

        Example:
            >>> EllipsoidObstacle.circle([0.0, 0.0], 2.0, dims=[0, 1]).shape.tolist()
            [[0.25, 0.0], [0.0, 0.25]]
        """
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

    def _violation_probability(self, m: Tensor, S: Tensor, method: str) -> Tensor:
        """``P(q(x) < 1)`` on the marginal ``(..., K)``: EXACT quadrature or the slab BOUND."""
        delta = m - self.center.to(dtype=m.dtype, device=m.device)
        if method == "exact":
            root = self._root.to(dtype=m.dtype, device=m.device)
            return ellipsoid_probability(
                delta, S, root, n_nodes=self.n_nodes, n_points=self.n_points, seed=QMC_SEED
            )
        A = self.shape.to(dtype=m.dtype, device=m.device)
        U = self._axes.to(dtype=m.dtype, device=m.device)
        half = self._axes_eig.to(dtype=m.dtype, device=m.device).rsqrt()
        # principal slabs: s_i = u_i^T (x_d - c) ~ N(u_i^T delta, u_i^T S u_i), |s_i| < half_i
        mu = delta @ U
        var = torch.einsum("ki,...kl,li->...i", U, S, U)
        p_axes = slab_probability(mu, var, half)
        # slab normal to n = A delta, half-width sqrt(n^T A^-1 n) = sqrt(q), q = delta^T A delta;
        # scaled by 1/sqrt(q): s = n^T (x_d - c) / sqrt(q) ~ N(sqrt(q), n^T S n / q), |s| < 1
        n = delta @ A
        q = (n * delta).sum(-1)
        has_dir = q > variance_floor(m.dtype)
        q_safe = torch.where(has_dir, q, torch.ones_like(q))
        var_n = torch.einsum("...k,...kl,...l->...", n, S, n) / q_safe
        p_dir = slab_probability(torch.sqrt(q_safe), var_n, torch.ones_like(q_safe))
        p_dir = torch.where(has_dir, p_dir, torch.ones_like(p_dir))
        return torch.minimum(p_axes.amin(-1), p_dir)
