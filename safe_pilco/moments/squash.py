"""Exact moments of squashed Gaussian actions (PILCO's ``gSin`` and ``gSat``).

For ``u ~ N(m, S)`` (``F`` dims) and amplitudes ``e: (F,)``:

* sine squashing ``g(u) = e ∘ sin(u)``:
  ``E[sin u_a] = exp(-S_aa/2) sin m_a`` and
  ``E[sin u_a sin u_b] = ½ [exp(-½ (S_aa + S_bb - 2 S_ab)) cos(m_a - m_b)
  - exp(-½ (S_aa + S_bb + 2 S_ab)) cos(m_a + m_b)]``;
* the smoother saturation ``g(u) = e ∘ (9 sin u + sin 3u) / 8``: the sine moments of the stacked
  Gaussian ``[u; 3u]`` mixed linearly.

Cross-covariances use Stein's lemma: for ``(x, u)`` jointly Gaussian,
``Cov[x, g(u)] = Cov[x, u] diag(E[g'(u)])``, so both functions return the expected derivative
``E[g'(u)]: (..., F)`` and never need ``S⁻¹``.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

SquashName = Literal["sin", "sat"]


def _unit_sine_moments(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``(..., F)`` and covariance ``(..., F, F)`` of ``sin(u)``, ``u ~ N(mean, cov)``."""
    var = cov.diagonal(dim1=-2, dim2=-1)
    mean_sin = torch.exp(-0.5 * var) * torch.sin(mean)
    var_sum = var[..., :, None] + var[..., None, :]
    diff = mean[..., :, None] - mean[..., None, :]
    total = mean[..., :, None] + mean[..., None, :]
    second = 0.5 * (
        torch.exp(-0.5 * var_sum + cov) * torch.cos(diff)
        - torch.exp(-0.5 * var_sum - cov) * torch.cos(total)
    )
    cov_sin = second - mean_sin[..., :, None] * mean_sin[..., None, :]
    return mean_sin, cov_sin


def squash_moments(
    mean: Tensor, cov: Tensor, amplitude: Tensor, kind: SquashName = "sin"
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the squashed action ``g(u)`` for ``u ~ N(mean, cov)``.

    Args:
        mean: ``(..., F)`` pre-squash mean.
        cov: ``(..., F, F)`` pre-squash covariance.
        amplitude: ``(F,)`` maximal action ``e`` (``|g(u)| <= e``).
        kind: ``"sin"`` (``e sin u``, PILCO's gSin) or ``"sat"`` (``e (9 sin u + sin 3u)/8``).

    Returns:
        mean_g: ``(..., F)``, cov_g: ``(..., F, F)``, and ``dgain: (..., F)`` the expected
        derivative ``E[g'(u)]``, so that ``Cov[x, g(u)] = Cov[x, u] * dgain`` (column scaling).
    """
    var = cov.diagonal(dim1=-2, dim2=-1)
    if kind == "sin":
        mean_s, cov_s = _unit_sine_moments(mean, cov)
        dgain = amplitude * torch.exp(-0.5 * var) * torch.cos(mean)
        mean_g = amplitude * mean_s
        cov_g = cov_s * (amplitude[:, None] * amplitude[None, :])
        return mean_g, cov_g, dgain
    if kind == "sat":
        F = mean.shape[-1]
        stacked_mean = torch.cat([mean, 3.0 * mean], dim=-1)
        stacked_cov = torch.cat(
            [torch.cat([cov, 3.0 * cov], dim=-1), torch.cat([3.0 * cov, 9.0 * cov], dim=-1)],
            dim=-2,
        )
        mean_s, cov_s = _unit_sine_moments(stacked_mean, stacked_cov)
        mix = torch.cat([9.0 * mean.new_ones(F), mean.new_ones(F)]) / 8.0
        mix = mix * torch.cat([amplitude, amplitude])
        mean_w = mean_s * mix
        mean_g = mean_w[..., :F] + mean_w[..., F:]
        cov_w = cov_s * (mix[:, None] * mix[None, :])
        cov_g = cov_w[..., :F, :F] + cov_w[..., :F, F:] + cov_w[..., F:, :F] + cov_w[..., F:, F:]
        dgain = (
            amplitude
            * (
                9.0 * torch.exp(-0.5 * var) * torch.cos(mean)
                + 3.0 * torch.exp(-4.5 * var) * torch.cos(3.0 * mean)
            )
            / 8.0
        )
        return mean_g, cov_g, dgain
    raise ValueError(f"kind: expected 'sin' or 'sat', got {kind!r}")


def squash(u: Tensor, amplitude: Tensor, kind: SquashName = "sin") -> Tensor:
    """Pointwise squashing ``g(u)`` of ``u: (..., F)`` (see :func:`squash_moments`)."""
    if kind == "sin":
        return amplitude * torch.sin(u)
    if kind == "sat":
        return amplitude * (9.0 * torch.sin(u) + torch.sin(3.0 * u)) / 8.0
    raise ValueError(f"kind: expected 'sin' or 'sat', got {kind!r}")
