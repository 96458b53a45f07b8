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

    Example:
        >>> import math, torch
        >>> m, S, e = (torch.tensor(v, dtype=torch.float64) for v in ([0.3], [[0.2]], [2.0]))
        >>> mean_g, cov_g, dgain = squash_moments(m, S, e, "sin")
        >>> abs(mean_g.item() - 2 * math.exp(-0.1) * math.sin(0.3)) < 1e-15  # e e^{-s/2} sin m
        True
        >>> abs(dgain.item() - 2 * math.exp(-0.1) * math.cos(0.3)) < 1e-15  # e e^{-s/2} cos m
        True
        >>> var = 2.0**2 * 0.5 * (1 - math.exp(-2 * 0.2) * math.cos(0.6)) - mean_g.item() ** 2
        >>> abs(cov_g.item() - var) < 1e-14  # e² (1 - e^{-2s} cos 2m) / 2 - E[g]²
        True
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
    """Pointwise squashing ``g(u)`` of ``u: (..., F)`` with amplitudes ``amplitude: (F,)``:
    ``e sin u`` (``"sin"``) or ``e (9 sin u + sin 3u) / 8`` (``"sat"``); ``|g(u)| <= e``
    (see :func:`squash_moments`).

    Example:
        >>> import math, torch
        >>> e = torch.tensor([2.0], dtype=torch.float64)
        >>> u = torch.tensor([[math.pi / 2]], dtype=torch.float64)
        >>> squash(u, e, "sin").item(), squash(u, e, "sat").item()  # both reach e at π/2
        (2.0, 2.0)
    """
    if kind == "sin":
        return amplitude * torch.sin(u)
    if kind == "sat":
        return amplitude * (9.0 * torch.sin(u) + torch.sin(3.0 * u)) / 8.0
    raise ValueError(f"kind: expected 'sin' or 'sat', got {kind!r}")
