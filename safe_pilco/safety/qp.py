r"""Quadratic programmes solved by OSQP in place: one problem set up once, updated every step.

The run-time filter (:mod:`safe_pilco.safety.filter`) and the GP-MPC
(:mod:`safe_pilco.safety.mpc`) solve, at every real step, a QP

.. math:: \min_v \; \tfrac12 v^\top P v + q^\top v \quad \text{s.t.} \quad l \le A v \le u

whose matrix ``A`` changes in value but not in sparsity pattern. :class:`InPlaceQP` sets the OSQP
problem up once from the pattern and then only updates ``q``, ``A``'s values, ``l`` and ``u``, so
that OSQP warm-starts from the previous solution. :func:`refine_on_active_set` polishes an OSQP
solution of a least-distance QP exactly on its active set.
"""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

__all__ = ["OSQP_SETTINGS", "InPlaceQP", "refine_on_active_set"]

#: OSQP settings shared by the filter's and the MPC's problems (each may override tolerances).
OSQP_SETTINGS: dict[str, object] = {
    "verbose": False,
    "eps_abs": 1e-8,
    "eps_rel": 1e-8,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "max_iter": 20000,
    "polishing": False,
    "warm_starting": True,
    "adaptive_rho": True,
}

_SOLVED = (osqp.SolverStatus.OSQP_SOLVED,)


class InPlaceQP:
    r"""``min ½ vᵀ P v + qᵀ v  s.t.  l <= A v <= u`` with a fixed dense pattern for ``A``.

    ``A``'s structure is given by a boolean mask; :meth:`solve` takes the dense matrix, copies
    the masked entries into OSQP's CSC values (``Ax``) and updates ``q``, ``l``, ``u`` in place.

    Args:
        P: ``(n, n)`` symmetric positive semi-definite (only its upper triangle is used).
        mask: ``(m, n)`` boolean, the entries of ``A`` that may be non-zero.
        accept_inaccurate: also accept OSQP's "solved inaccurate" status.
        settings: OSQP settings (e.g. :data:`OSQP_SETTINGS`).

    Attributes:
        n, m: variables and constraint rows.
        last_dual: ``(m,)`` the dual ``y`` of the last accepted solution (OSQP's sign convention:
            ``y > 0`` where the upper bound is active, ``y < 0`` where the lower bound is).

    Example:
        >>> # min (v - 2)^2 s.t. v <= 1, i.e. P = 2, q = -4: the solution is the bound v = 1
        >>> qp = InPlaceQP(np.array([[2.0]]), np.ones((1, 1), dtype=bool), **OSQP_SETTINGS)
        >>> v, status = qp.solve(np.array([-4.0]), np.ones((1, 1)), np.array([-np.inf]), np.array([1.0]))
        >>> round(float(v[0]), 6), status
        (1.0, 'solved')
        >>> v, _ = qp.solve(np.array([-4.0]), np.ones((1, 1)), np.array([-np.inf]), np.array([3.0]))
        >>> round(float(v[0]), 6)  # the bound no longer binds
        2.0
    """

    def __init__(
        self,
        P: np.ndarray,
        mask: np.ndarray,
        *,
        accept_inaccurate: bool = False,
        **settings: object,
    ) -> None:
        self._accept = (
            (*_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) if accept_inaccurate else _SOLVED
        )
        P_csc = sp.csc_matrix(np.triu(P))
        rows, cols = np.nonzero(mask)
        order = np.lexsort((rows, cols))  # CSC order: by column, then by row
        self._rows, self._cols = rows[order], cols[order]
        A = sp.csc_matrix(
            (np.ones(len(rows)), (self._rows, self._cols)), shape=mask.shape, dtype=np.float64
        )
        A.sort_indices()
        if not (np.array_equal(A.indices, self._rows) and A.nnz == len(rows)):
            raise AssertionError("unexpected CSC layout")
        self._solver = osqp.OSQP()
        m, n = mask.shape
        self._solver.setup(
            P_csc, np.zeros(n), A, -np.full(m, np.inf), np.full(m, np.inf), **settings
        )
        self.n, self.m = n, m
        self.last_dual = np.zeros(m)

    def solve(
        self, q: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray | None, str]:
        """Solve with the linear term ``q: (n,)``, the dense ``A: (m, n)`` (only its masked entries
        are read) and the bounds ``lo, hi: (m,)`` (``+-inf`` allowed).

        Returns ``(v, status)``: ``v: (n,)`` if OSQP's status is accepted and ``v`` is finite,
        else ``None``; ``status`` is OSQP's status string.
        """
        self._solver.update(q=q, Ax=A[self._rows, self._cols], l=lo, u=hi)
        res = self._solver.solve(raise_error=False)
        if res.info.status_val in self._accept and res.x is not None and np.isfinite(res.x).all():
            self.last_dual = np.asarray(res.y, dtype=np.float64)
            return np.asarray(res.x, dtype=np.float64), res.info.status
        return None, res.info.status


def refine_on_active_set(
    u: np.ndarray,
    y: np.ndarray,
    W: np.ndarray,
    target: np.ndarray,
    A: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
) -> np.ndarray:
    r"""Exact solution on OSQP's active set (an active-set "polish"), when it checks out.

    For the least-distance QP :math:`\min_u (u - u_p)^\top W (u - u_p)` s.t.
    :math:`lo \le A u \le hi`, with OSQP's solution ``u: (F,)`` and dual ``y: (m,)``
    (``W: (F, F)``, ``target`` :math:`= u_p: (F,)`, ``A: (m, F)``, ``lo, hi: (m,)``). Rows with a
    non-zero dual (OSQP: ``y > 0`` upper bound, ``y < 0`` lower bound active) are made equalities
    and the KKT system ``[2W  A_actᵀ; A_act  0] [u; λ] = [2W u_p; bound]`` is solved. The refined
    point is returned only if it is feasible (to 1e-9) and its multipliers have the signs of a KKT
    point; otherwise OSQP's own solution ``u`` is returned.

    Example:
        >>> # min (u - 2)^2 s.t. u <= 1: an approximate solution with the upper bound active
        >>> u = refine_on_active_set(
        ...     np.array([1.0001]), np.array([2.0]), np.eye(1), np.array([2.0]),
        ...     np.ones((1, 1)), np.array([-np.inf]), np.array([1.0]),
        ... )
        >>> u.tolist()
        [1.0]
    """
    scale = 1e-7 * max(1.0, float(np.abs(y).max(initial=0.0)))
    upper, lower = y > scale, y < -scale
    active = upper | lower
    F = len(u)
    k = int(active.sum())
    if k > F:
        return u
    A_act = A[active]
    rhs_b = np.where(upper, hi, lo)[active]
    kkt = np.block([[2.0 * W, A_act.T], [A_act, np.zeros((k, k))]])
    try:
        sol = np.linalg.solve(kkt, np.concatenate([2.0 * W @ target, rhs_b]))
    except np.linalg.LinAlgError:
        return u
    v, lam = sol[:F], sol[F:]
    Av = A @ v
    sign = np.where(upper, 1.0, -1.0)[active]
    tol = 1e-9 * (1.0 + np.abs(np.concatenate([lo[np.isfinite(lo)], hi[np.isfinite(hi)]])).max())
    if np.all(Av <= hi + tol) and np.all(Av >= lo - tol) and np.all(sign * lam >= -1e-9):
        return v
    return u
