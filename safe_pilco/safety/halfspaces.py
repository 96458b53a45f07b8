r"""Constraints as half-spaces near a point: the linear constraints of the filter's and the MPC's QPs.

Each constraint of :mod:`safe_pilco.safety.constraints` becomes a fixed number
(:func:`num_halfspaces`) of half-spaces ``a^T x <= b`` in raw state units, the safe side being
``a^T x <= b`` (:func:`linearize_constraint`):

* a :class:`~safe_pilco.safety.constraints.HalfspaceConstraint` is itself;
* a safe-inside :class:`~safe_pilco.safety.constraints.BoxConstraint` is its ``2K`` faces (an
  infinite bound gives the row ``0^T x <= +inf``);
* a keep-out box is the face through which the point is closest to leaving (or furthest outside);
* an :class:`~safe_pilco.safety.constraints.EllipsoidObstacle` (circles included) is its supporting
  half-space at the boundary point ``c + (x_d - c) / sqrt(q(x))`` on the ray from the centre
  through the point (for a circle: the tangent at the nearest boundary point). The supporting
  half-space excludes the whole (convex) obstacle, so it is conservative.
"""

from __future__ import annotations

import math

import numpy as np

from .constraints import BoxConstraint, Constraint, EllipsoidObstacle, HalfspaceConstraint

__all__ = ["linearize_constraint", "num_halfspaces"]


def num_halfspaces(constraint: Constraint) -> int:
    """How many half-spaces :func:`linearize_constraint` returns for ``constraint``.

    Raises :class:`TypeError` for a constraint that is not a half-space, box or ellipsoid.

    Example:
        >>> from safe_pilco.safety import BoxConstraint, EllipsoidObstacle
        >>> num_halfspaces(BoxConstraint([-1, -1], [1, 1], dims=[0, 1]))  # the four faces
        4
        >>> num_halfspaces(EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 1]))
        1
    """
    if isinstance(constraint, BoxConstraint) and constraint.safe_inside:
        return 2 * len(constraint.dims)
    if isinstance(constraint, HalfspaceConstraint | BoxConstraint | EllipsoidObstacle):
        return 1
    raise TypeError(
        f"constraint: expected a HalfspaceConstraint, BoxConstraint or EllipsoidObstacle, got "
        f"{type(constraint).__name__}"
    )


def linearize_constraint(
    constraint: Constraint, point: np.ndarray, fallback: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces ``A x <= b`` (raw state units) approximating ``constraint`` near ``point``.

    Args:
        constraint: a half-space, box or ellipsoid constraint.
        point: ``(D,)`` the predicted state at which non-convex constraints are linearised.
        fallback: ``(D,)`` a second point (e.g. the current state) whose direction from an
            ellipsoid's centre is used when ``point`` is exactly at the centre.

    Returns:
        ``A: (k, D)``, ``b: (k,)`` with ``k = num_halfspaces(constraint)``; infinite box bounds
        give rows ``0ᵀ x <= +inf``. The safe side is ``A x <= b`` (the project's ``g <= 0``).

    Example:
        >>> from safe_pilco.safety import EllipsoidObstacle
        >>> circle = EllipsoidObstacle.circle([0.0, 0.0], 1.0, dims=[0, 1])
        >>> A, b = linearize_constraint(circle, np.array([2.0, 0.0]))  # the tangent x_0 >= 1
        >>> A.tolist(), b.tolist()
        ([[-1.0, -0.0]], [-1.0])
    """
    point = np.asarray(point, dtype=np.float64)
    D = point.shape[0]
    if isinstance(constraint, HalfspaceConstraint):
        return constraint.a.numpy()[None, :].copy(), np.array([constraint.b])
    if isinstance(constraint, BoxConstraint):
        dims = list(constraint.dims)
        low, high = constraint.low.numpy(), constraint.high.numpy()
        if constraint.safe_inside:
            A = np.zeros((2 * len(dims), D))
            b = np.empty(2 * len(dims))
            for k, d in enumerate(dims):
                finite_hi, finite_lo = math.isfinite(high[k]), math.isfinite(low[k])
                A[2 * k, d] = 1.0 if finite_hi else 0.0
                b[2 * k] = high[k] if finite_hi else math.inf
                A[2 * k + 1, d] = -1.0 if finite_lo else 0.0
                b[2 * k + 1] = -low[k] if finite_lo else math.inf
            return A, b
        # keep-out box: unsafe where x_k - l_k > 0 and h_k - x_k > 0 for all k; keep the face
        # with the smallest depth, i.e. the side the point is closest to leaving through.
        xd = point[dims]
        depths = np.concatenate([xd - low, high - xd])  # (2K,): x_k - l_k, then h_k - x_k
        depths = np.where(np.isfinite(depths), depths, np.inf)
        j = int(np.argmin(depths))
        A = np.zeros((1, D))
        K = len(dims)
        if j < K:  # stay below the low face: x_d <= l
            A[0, dims[j]] = 1.0
            return A, np.array([low[j]])
        A[0, dims[j - K]] = -1.0  # stay above the high face: -x_d <= -h
        return A, np.array([-high[j - K]])
    if isinstance(constraint, EllipsoidObstacle):
        dims = list(constraint.dims)
        c = constraint.center.numpy()
        S = constraint.shape.numpy()
        delta = point[dims] - c
        q = float(delta @ S @ delta)
        if not q > 1e-24 and fallback is not None:
            delta = np.asarray(fallback, dtype=np.float64)[dims] - c
            q = float(delta @ S @ delta)
        if not q > 1e-24:
            delta = np.zeros(len(dims))
            delta[0] = 1.0
            q = float(delta @ S @ delta)
        boundary = c + delta / math.sqrt(q)
        normal = S @ (boundary - c)  # outward normal at the boundary point
        A = np.zeros((1, D))
        A[0, dims] = -normal  # safe side: normalᵀ (x_d - boundary) >= 0
        return A, np.array([-float(normal @ boundary)])
    raise TypeError(
        f"constraint: expected a HalfspaceConstraint, BoxConstraint or EllipsoidObstacle, got "
        f"{type(constraint).__name__}"
    )
