"""Random Gaussians shared by the safety tests (imported by name: test folders are on sys.path)."""

from __future__ import annotations

import torch

F64 = torch.float64


def spd(d: int, seed: int, scale: float = 1.0, corr: float = 0.8) -> torch.Tensor:
    """A random correlated ``(d, d)`` SPD matrix (seeded), scaled by ``scale**2`` and by
    ``sqrt(1 + 0.5 i)`` per row and column."""
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(d, d, generator=g, dtype=F64)
    S = L @ L.T
    sd = S.diagonal().sqrt()
    R = S / (sd[:, None] * sd[None, :])
    R = corr * R + (1 - corr) * torch.eye(d, dtype=F64)
    return (
        scale**2
        * R
        * (1 + 0.5 * torch.arange(d, dtype=F64))[:, None].sqrt()
        * (1 + 0.5 * torch.arange(d, dtype=F64))[None, :].sqrt()
    )
