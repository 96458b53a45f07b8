"""Guarded dense linear algebra used by the GP models and the RBF controller."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from .errors import NumericalError


def jittered_cholesky(
    matrix: Tensor, *, name: str = "matrix", max_tries: int = 6, initial_jitter: float = 1e-10
) -> tuple[Tensor, float]:
    """Lower Cholesky factor of ``matrix: (..., n, n)``, adding diagonal jitter if needed.

    Steps: try the plain factorisation; on failure add ``jitter * mean(diag)`` to the diagonal
    with ``jitter = initial_jitter * 10**k`` for ``k = 0 .. max_tries - 1`` and retry. A warning
    reports the jitter that was needed; :class:`NumericalError` is raised when all tries fail or
    the matrix holds NaN/inf.

    Returns:
        chol: ``(..., n, n)`` lower-triangular factor, and the relative jitter used (0.0 if none).

    Example:
        >>> import warnings, torch
        >>> A = torch.tensor([[4.0, 2.0], [2.0, 3.0]], dtype=torch.float64)
        >>> chol, jitter = jittered_cholesky(A)
        >>> bool(torch.allclose(chol @ chol.T, A)), jitter
        (True, 0.0)
        >>> singular = torch.ones(2, 2, dtype=torch.float64)  # rank 1: the plain Cholesky fails
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     chol, jitter = jittered_cholesky(singular, name="ones")
        >>> jitter > 0, len(caught), bool(torch.allclose(chol @ chol.T, singular, atol=1e-6))
        (True, 1, True)
    """
    if not bool(torch.isfinite(matrix).all()):
        raise NumericalError(f"{name}: cannot factorise, it contains NaN/inf")
    chol, info = torch.linalg.cholesky_ex(matrix)
    if not bool((info > 0).any()):
        return chol, 0.0
    scale = matrix.diagonal(dim1=-2, dim2=-1).abs().mean(-1, keepdim=True).clamp_min(1e-300)
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    jitter = initial_jitter
    for _ in range(max_tries):
        chol, info = torch.linalg.cholesky_ex(matrix + (jitter * scale)[..., None] * eye)
        if not bool((info > 0).any()):
            warnings.warn(
                f"{name}: Cholesky needed a diagonal jitter of {jitter:.1e} x mean(diag)",
                RuntimeWarning,
                stacklevel=2,
            )
            return chol, jitter
        jitter *= 10.0
    raise NumericalError(
        f"{name} of shape {tuple(matrix.shape)}: Cholesky failed even with a diagonal jitter of "
        f"{jitter / 10:.1e} x mean(diag); the matrix is far from positive definite"
    )
