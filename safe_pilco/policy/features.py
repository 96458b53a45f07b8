"""Which state features the controller and the dynamics model see.

PILCO represents angles through their sine and cosine: the state ``x: (D,)`` is augmented to
``φ = [x, sin θ, cos θ]`` (``θ = x[angle_dims]``, ``K`` angles, ``D + 2K`` features) and the
controller and the GP each read a subset of ``φ``. By default both read every non-angle
coordinate and the sines and cosines (the raw angles are left out, as in PILCO); without angles
both read the whole state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..moments.trig import trig_features, trig_moments


@dataclass(frozen=True)
class StateFeatures:
    """Feature map of a ``state_dim``-dimensional state.

    Args:
        state_dim: ``D``.
        angle_dims: indices of angle coordinates (augmented by sin/cos).
        policy_dims: indices into ``φ`` read by the controller (default: see module doc).
        model_dims: indices into ``φ`` read by the dynamics GP (default: see module doc).
    """

    state_dim: int
    angle_dims: tuple[int, ...] = ()
    policy_dims: tuple[int, ...] | None = None
    model_dims: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        D = self.state_dim
        if D < 1:
            raise ValueError(f"state_dim: expected >= 1, got {D}")
        angles = tuple(int(a) for a in self.angle_dims)
        if any(not 0 <= a < D for a in angles) or len(set(angles)) != len(angles):
            raise ValueError(
                f"angle_dims: expected distinct indices in [0, {D}), got {list(self.angle_dims)}"
            )
        object.__setattr__(self, "angle_dims", angles)
        default = tuple(i for i in range(D) if i not in angles) + tuple(
            range(D, D + 2 * len(angles))
        )
        for name in ("policy_dims", "model_dims"):
            dims = getattr(self, name)
            dims = default if dims is None else tuple(int(i) for i in dims)
            if not dims or any(not 0 <= i < self.feature_dim for i in dims):
                raise ValueError(
                    f"{name}: expected indices in [0, {self.feature_dim}) of the features "
                    f"[x, sin θ, cos θ], got {list(dims)}"
                )
            object.__setattr__(self, name, dims)

    @property
    def feature_dim(self) -> int:
        """``D + 2K``."""
        return self.state_dim + 2 * len(self.angle_dims)

    @property
    def is_identity(self) -> bool:
        """True when controller and model both read exactly the state ``x``."""
        full = tuple(range(self.state_dim))
        return not self.angle_dims and self.policy_dims == full and self.model_dims == full

    @classmethod
    def identity(cls, state_dim: int) -> StateFeatures:
        return cls(state_dim)

    def features(self, x: Tensor) -> Tensor:
        """``φ(x): (..., D + 2K)`` for states ``x: (..., D)``."""
        return trig_features(x, self.angle_dims) if self.angle_dims else x

    def policy_input(self, x: Tensor) -> Tensor:
        """What the controller reads at state ``x: (..., D)``: ``(..., len(policy_dims))``."""
        if self.is_identity:
            return x
        return self.features(x)[..., list(self.policy_dims)]  # type: ignore[arg-type]

    def model_input(self, x: Tensor, u: Tensor) -> Tensor:
        """GP input ``[φ(x)[model_dims], u]`` for ``x: (..., D)`` and ``u: (..., F)``."""
        phi = x if self.is_identity else self.features(x)[..., list(self.model_dims)]  # type: ignore[arg-type]
        return torch.cat([phi, u], dim=-1)

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``E[φ]: (..., D+2K)``, ``Cov[φ]: (..., D+2K, D+2K)``, ``Cov[x, φ]: (..., D, D+2K)``."""
        if not self.angle_dims:
            return mean, cov, cov
        return trig_moments(mean, cov, self.angle_dims)


def select(mean: Tensor, cov: Tensor, dims: Sequence[int]) -> tuple[Tensor, Tensor]:
    """Marginal of the coordinates ``dims`` of ``N(mean, cov)``."""
    idx = list(dims)
    return mean[..., idx], cov[..., idx, :][..., :, idx]
