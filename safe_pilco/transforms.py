"""An explicit, invertible affine normalisation of states: ``z = (x - offset) / scale``.

The GP model and the propagation may work on normalised states ``z`` while costs and
constraints stay in raw units: :meth:`StateNormalizer.to_raw_gaussian` maps a Gaussian on ``z``
to the Gaussian on ``x`` (``mean_x = scale ∘ mean_z + offset``, ``cov_x = diag(scale) cov_z
diag(scale)``), which is exact because the map is affine. Angle coordinates are left unscaled
(scale 1, offset 0) so that their sines and cosines keep their meaning.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ._validation import as_tensor, check_finite, check_positive


class StateNormalizer:
    """``z = (x - offset) / scale`` with ``offset, scale: (D,)`` (``scale > 0``).

    Gaussians map exactly: ``N(m, S)`` on ``x`` is ``N((m - offset) / scale,
    diag(scale)⁻¹ S diag(scale)⁻¹)`` on ``z``.

    Example:
        >>> import torch
        >>> norm = StateNormalizer([1.0, 0.0], [2.0, 0.5])
        >>> x = torch.tensor([3.0, 1.0], dtype=torch.float64)
        >>> norm.normalize(x).tolist(), norm.to_raw(norm.normalize(x)).tolist()
        ([1.0, 2.0], [3.0, 1.0])
        >>> mean, cov = norm.to_raw_gaussian(torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64))
        >>> mean.tolist(), cov.tolist()  # cov_x = diag(scale) I diag(scale)
        ([1.0, 0.0], [[4.0, 0.0], [0.0, 0.25]])
        >>> StateNormalizer([0.0], [0.0])
        Traceback (most recent call last):
        ...
        ValueError: scale: expected all entries > 0, got min 0 in a tensor of shape (1,)
    """

    def __init__(self, offset: Tensor, scale: Tensor) -> None:
        self.offset = as_tensor(offset, "offset")
        self.scale = as_tensor(scale, "scale", dtype=self.offset.dtype)
        if self.offset.dim() != 1 or self.scale.shape != self.offset.shape:
            raise ValueError(
                f"offset {tuple(self.offset.shape)}, scale {tuple(self.scale.shape)}: expected "
                "two vectors of the same shape (D,)"
            )
        check_finite(self.offset, "offset")
        check_positive(self.scale, "scale")

    @property
    def state_dim(self) -> int:
        """``D``."""
        return self.offset.shape[0]

    @classmethod
    def identity(cls, state_dim: int) -> StateNormalizer:
        """``z = x``: offset 0, scale 1 (float64)."""
        return cls(
            torch.zeros(state_dim, dtype=torch.float64), torch.ones(state_dim, dtype=torch.float64)
        )

    @classmethod
    def from_data(
        cls, states: np.ndarray | Tensor, angle_dims: Sequence[int] = (), min_scale: float = 1e-6
    ) -> StateNormalizer:
        """Mean and standard deviation (``1/N``) of ``states: (N, D)``, the scale at least
        ``min_scale``; angle dims keep scale 1, offset 0 (a single state: scale 1).

        Example:
            >>> import torch
            >>> states = torch.tensor([[0.0, 3.0], [2.0, -3.0]], dtype=torch.float64)
            >>> norm = StateNormalizer.from_data(states, angle_dims=[1])
            >>> norm.offset.tolist(), norm.scale.tolist()
            ([1.0, 0.0], [1.0, 1.0])
        """
        x = as_tensor(states, "states")
        if x.dim() != 2 or x.shape[0] < 1:
            raise ValueError(f"states: expected shape (N, D) with N >= 1, got {tuple(x.shape)}")
        offset = x.mean(0)
        scale = (
            x.std(0, unbiased=False).clamp_min(min_scale)
            if x.shape[0] > 1
            else torch.ones_like(offset)
        )
        for a in angle_dims:
            offset[a], scale[a] = 0.0, 1.0
        return cls(offset, scale)

    def normalize(self, x: Tensor) -> Tensor:
        """``z = (x - offset) / scale`` for ``x: (..., D)``."""
        return (x - self.offset.to(x)) / self.scale.to(x)

    def to_raw(self, z: Tensor) -> Tensor:
        """``x = scale ∘ z + offset`` for ``z: (..., D)``."""
        return z * self.scale.to(z) + self.offset.to(z)

    def normalize_gaussian(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
        """``N(mean, cov)`` on ``x`` to the Gaussian on ``z``: ``(..., D)``, ``(..., D, D)``."""
        s = self.scale.to(mean)
        return self.normalize(mean), cov / (s[:, None] * s[None, :])

    def to_raw_gaussian(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
        """``N(mean, cov)`` on ``z`` to the Gaussian on ``x``: ``(..., D)``, ``(..., D, D)``."""
        s = self.scale.to(mean)
        return self.to_raw(mean), cov * (s[:, None] * s[None, :])

    def state_dict(self) -> dict[str, list[float]]:
        """``{"offset": [...], "scale": [...]}`` (JSON-ready; :meth:`from_state_dict` reads it)."""
        return {"offset": self.offset.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_state_dict(cls, state: dict[str, list[float]]) -> StateNormalizer:
        """The normaliser saved by :meth:`state_dict` (float64)."""
        return cls(
            torch.tensor(state["offset"], dtype=torch.float64),
            torch.tensor(state["scale"], dtype=torch.float64),
        )
