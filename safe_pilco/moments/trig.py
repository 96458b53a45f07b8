"""Exact moments of sine/cosine features of Gaussian angles (PILCO's ``gTrig``).

For ``x ~ N(m, S)`` with angle coordinates ``θ = x[angle_dims]`` (``K`` of them) the augmented
vector ``φ = [x, sin θ, cos θ]`` (``D + 2K``) has, with ``σ²_i = S_θiθi`` and ``c_ij = S_θiθj``:

* ``E[sin θ_i] = e^{-σ²_i/2} sin m_i``, ``E[cos θ_i] = e^{-σ²_i/2} cos m_i``;
* ``E[sin θ_i sin θ_j] = ½ (e^{-½(σ²_i+σ²_j-2c_ij)} cos(m_i-m_j) - e^{-½(σ²_i+σ²_j+2c_ij)} cos(m_i+m_j))``,
  ``E[cos θ_i cos θ_j]`` the same with ``+`` between the terms, and
  ``E[sin θ_i cos θ_j] = ½ (e^{-½(…+2c_ij)} sin(m_i+m_j) + e^{-½(…-2c_ij)} sin(m_i-m_j))``;
* ``Cov[x, sin θ_i] = S[:, θ_i] E[cos θ_i]`` and ``Cov[x, cos θ_i] = -S[:, θ_i] E[sin θ_i]``
  (Stein's lemma).

The order ``[x, sin θ_1 … sin θ_K, cos θ_1 … cos θ_K]`` differs from pilco-matlab's ``gTrig``,
which interleaves ``[sin θ_1, cos θ_1, sin θ_2, …]``:
:meth:`~safe_pilco.policy.features.StateFeatures.pilco_matlab_order` maps between them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def trig_features(x: Tensor, angle_dims: Sequence[int]) -> Tensor:
    """``φ = [x, sin θ, cos θ]`` for ``x: (..., D)``, ``θ = x[angle_dims]``; returns
    ``(..., D + 2K)``.

    Example:
        >>> import math, torch
        >>> phi = trig_features(torch.tensor([[1.0, math.pi / 6]], dtype=torch.float64), [1])
        >>> [round(v, 12) for v in phi[0].tolist()]  # [x, θ, sin θ, cos θ]
        [1.0, 0.523598775598, 0.5, 0.866025403784]
    """
    theta = x[..., list(angle_dims)]
    return torch.cat([x, torch.sin(theta), torch.cos(theta)], dim=-1)


def trig_moments(
    mean: Tensor, cov: Tensor, angle_dims: Sequence[int]
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``φ = [x, sin θ, cos θ]`` for ``x ~ N(mean, cov)``.

    Args:
        mean: ``(..., D)``; cov: ``(..., D, D)``; angle_dims: the ``K`` angle indices.

    Returns:
        mean_phi ``(..., D + 2K)``, cov_phi ``(..., D + 2K, D + 2K)``, and
        ``Cov[x, φ]: (..., D, D + 2K)``.

    Example:
        >>> import math, torch
        >>> m = torch.tensor([0.4, 1.0], dtype=torch.float64)
        >>> S = torch.tensor([[0.2, 0.05], [0.05, 0.3]], dtype=torch.float64)
        >>> mean, cov, cross = trig_moments(m, S, [1])  # φ = [x₀, θ, sin θ, cos θ]
        >>> abs(mean[2].item() - math.exp(-0.15) * math.sin(1.0)) < 1e-15  # e^{-σ²/2} sin m
        True
        >>> abs(cross[0, 3].item() + 0.05 * mean[2].item()) < 1e-15  # Cov[x₀, cos θ] = -S₀θ E[sin θ]
        True
        >>> bool(torch.allclose(cov, cov.T))
        True
    """
    idx = list(angle_dims)
    m = mean[..., idx]  # (..., K)
    s_x_theta = cov[..., :, idx]  # (..., D, K)
    s = s_x_theta[..., idx, :]  # (..., K, K)
    var = s.diagonal(dim1=-2, dim2=-1)
    damp = torch.exp(-0.5 * var)
    e_sin, e_cos = damp * torch.sin(m), damp * torch.cos(m)
    var_sum = var[..., :, None] + var[..., None, :]
    e_minus = torch.exp(-0.5 * var_sum + s)  # exp(-½ Var(θ_i - θ_j))
    e_plus = torch.exp(-0.5 * var_sum - s)  # exp(-½ Var(θ_i + θ_j))
    diff = m[..., :, None] - m[..., None, :]
    total = m[..., :, None] + m[..., None, :]
    ss = 0.5 * (e_minus * torch.cos(diff) - e_plus * torch.cos(total))
    cc = 0.5 * (e_minus * torch.cos(diff) + e_plus * torch.cos(total))
    sc = 0.5 * (e_plus * torch.sin(total) + e_minus * torch.sin(diff))  # E[sin θ_i cos θ_j]
    cov_ss = ss - e_sin[..., :, None] * e_sin[..., None, :]
    cov_cc = cc - e_cos[..., :, None] * e_cos[..., None, :]
    cov_sc = sc - e_sin[..., :, None] * e_cos[..., None, :]
    cross_trig = torch.cat(
        [s_x_theta * e_cos[..., None, :], -s_x_theta * e_sin[..., None, :]], dim=-1
    )  # (..., D, 2K)
    trig_cov = torch.cat(
        [
            torch.cat([cov_ss, cov_sc], dim=-1),
            torch.cat([cov_sc.transpose(-1, -2), cov_cc], dim=-1),
        ],
        dim=-2,
    )
    mean_phi = torch.cat([mean, e_sin, e_cos], dim=-1)
    cov_phi = torch.cat(
        [
            torch.cat([cov, cross_trig], dim=-1),
            torch.cat([cross_trig.transpose(-1, -2), trig_cov], dim=-1),
        ],
        dim=-2,
    )
    cross = torch.cat([cov, cross_trig], dim=-1)
    return mean_phi, cov_phi, cross
