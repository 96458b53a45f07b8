"""Input checks shared by the public entry points.

Every check raises :class:`ValueError` (or :class:`TypeError` for non-tensors) with a message that
names the argument, the shape or value it got and what was expected. The checks run at public
entry points only; the inner loops of propagation call the unchecked private functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def as_tensor(
    value: object,
    name: str,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | None = None,
) -> Tensor:
    """Convert ``value`` to a floating tensor.

    Tensors keep their floating dtype and device unless ``dtype``/``device`` are given; Python
    numbers, lists and arrays become float64 (never torch's float32 default).
    """
    if isinstance(value, Tensor):
        tensor = value
        if dtype is not None or device is not None:
            tensor = tensor.to(dtype=dtype or tensor.dtype, device=device or tensor.device)
    else:
        try:
            tensor = torch.as_tensor(value, dtype=dtype or torch.float64, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(
                f"{name}: expected a tensor or array of numbers, got {value!r}"
            ) from exc
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.float64)
    return tensor


def check_finite(tensor: Tensor, name: str) -> None:
    """Raise if ``tensor`` holds NaN or inf."""
    if not bool(torch.isfinite(tensor).all()):
        bad = int((~torch.isfinite(tensor)).sum())
        raise ValueError(
            f"{name}: expected finite values, got {bad} NaN/inf entries in a tensor of shape "
            f"{tuple(tensor.shape)}"
        )


def check_last_dims(tensor: Tensor, name: str, expected: Sequence[int | None], spec: str) -> None:
    """Check the trailing dimensions of ``tensor`` (``None`` matches any size).

    ``spec`` is the human-readable expected shape, e.g. ``"(..., E)"`` or ``"(n, E)"``.
    """
    nd = len(expected)
    if tensor.dim() < nd or any(
        want is not None and got != want
        for got, want in zip(tensor.shape[tensor.dim() - nd :], expected, strict=True)
    ):
        sizes = ", ".join("?" if e is None else str(e) for e in expected)
        raise ValueError(
            f"{name}: expected shape {spec} with trailing dims ({sizes}), got {tuple(tensor.shape)}"
        )


def check_exact_dims(tensor: Tensor, name: str, expected: Sequence[int | None], spec: str) -> None:
    """Check the full shape of ``tensor`` (``None`` matches any size)."""
    if tensor.dim() != len(expected):
        raise ValueError(f"{name}: expected shape {spec}, got {tuple(tensor.shape)}")
    check_last_dims(tensor, name, expected, spec)


def check_covariance(cov: Tensor, name: str, *, rtol: float = 1e-8) -> None:
    """Check that ``cov: (..., E, E)`` is finite, symmetric and positive semi-definite.

    Symmetry is checked to a relative tolerance of ``1e-8`` (``1e-4`` in float32) of the largest
    entry; positive semi-definiteness allows eigenvalues down to ``-rtol * max|eig|`` (round-off).
    """
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(
            f"{name}: expected a square covariance (..., E, E), got {tuple(cov.shape)}"
        )
    check_finite(cov, name)
    if cov.numel() == 0:
        return
    scale = cov.abs().amax(dim=(-2, -1)).clamp_min(torch.finfo(cov.dtype).tiny)
    sym_tol = 1e-8 if cov.dtype == torch.float64 else 1e-4
    asym = (cov - cov.transpose(-1, -2)).abs().amax(dim=(-2, -1))
    if bool((asym > sym_tol * scale).any()):
        raise ValueError(
            f"{name}: covariance of shape {tuple(cov.shape)} is not symmetric "
            f"(max |C - C^T| = {float(asym.max()):.3g})"
        )
    eig = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(-1, -2)))
    tol = max(rtol, 10 * torch.finfo(cov.dtype).eps)
    scale = eig.abs().amax(-1).clamp_min(torch.finfo(cov.dtype).tiny)
    if bool((eig[..., 0] < -tol * scale).any()):
        raise ValueError(
            f"{name}: covariance of shape {tuple(cov.shape)} is not positive semi-definite "
            f"(smallest eigenvalue {float(eig[..., 0].min()):.3g})"
        )


def check_gaussian(mean: Tensor, cov: Tensor, dim: int, mean_name: str, cov_name: str) -> None:
    """Check a batch of Gaussians ``mean: (..., dim)``, ``cov: (..., dim, dim)``."""
    check_last_dims(mean, mean_name, (dim,), f"(..., {dim})")
    check_finite(mean, mean_name)
    check_last_dims(cov, cov_name, (dim, dim), f"(..., {dim}, {dim})")
    if cov.shape[:-2] != mean.shape[:-1]:
        try:
            torch.broadcast_shapes(cov.shape[:-2], mean.shape[:-1])
        except RuntimeError as exc:
            raise ValueError(
                f"{mean_name} {tuple(mean.shape)} and {cov_name} {tuple(cov.shape)}: batch "
                "dimensions do not broadcast"
            ) from exc
    check_covariance(cov, cov_name)


def check_positive(tensor: Tensor, name: str, *, allow_zero: bool = False) -> None:
    """Raise unless every entry is > 0 (or >= 0 with ``allow_zero``) and finite."""
    check_finite(tensor, name)
    bad = (tensor < 0) if allow_zero else (tensor <= 0)
    if bool(bad.any()):
        relation = ">= 0" if allow_zero else "> 0"
        raise ValueError(
            f"{name}: expected all entries {relation}, got min {float(tensor.min()):.3g} in a "
            f"tensor of shape {tuple(tensor.shape)}"
        )
