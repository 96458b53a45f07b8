"""Which state features the controller and the dynamics model see.

PILCO represents angles through their sine and cosine: the state ``x: (D,)`` is augmented to
``φ = [x, sin θ, cos θ]`` (``θ = x[angle_dims]``, ``K`` angles, ``D + 2K`` features) and the
controller and the GP each read a subset of ``φ``. By default both read every non-angle
coordinate and the sines and cosines (the raw angles are left out, as in PILCO); without angles
both read the whole state.

pilco-matlab orders the same features differently: its ``gTrig`` interleaves them per angle,
``[x, sin θ_1, cos θ_1, …, sin θ_K, cos θ_K]``, where safe_pilco keeps the sines together and
then the cosines. :meth:`StateFeatures.pilco_matlab_order` is the permutation between the two
and :meth:`StateFeatures.from_pilco_matlab` reads pilco-matlab's 1-based ``angi``, ``poli`` and
``dyni``, keeping the controller's and the GP's inputs in pilco-matlab's order (see
``docs/porting.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..moments.trig import trig_features, trig_moments


@dataclass(frozen=True)
class StateFeatures:
    """Feature map ``φ(x) = [x, sin θ, cos θ]`` of a ``state_dim``-dimensional state and the
    features the controller and the GP read.

    Args:
        state_dim: ``D``.
        angle_dims: the ``K`` indices of angle coordinates ``θ = x[angle_dims]`` (augmented by
            sin/cos).
        policy_dims: indices into ``φ: (D + 2K,)`` read by the controller (default: see the
            module's docstring).
        model_dims: indices into ``φ`` read by the dynamics GP (default: see the module's
            docstring).

    Example:
        >>> import math, torch
        >>> f = StateFeatures(2, angle_dims=(1,))  # x = [θ̇, θ]
        >>> f.feature_dim, f.policy_dims  # φ = [θ̇, θ, sin θ, cos θ]; the raw angle left out
        (4, (0, 2, 3))
        >>> x = torch.tensor([0.5, math.pi / 2], dtype=torch.float64)
        >>> [round(v, 12) for v in f.policy_input(x).tolist()]
        [0.5, 1.0, 0.0]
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
        """``D + 2K``: the length of ``φ``."""
        return self.state_dim + 2 * len(self.angle_dims)

    @property
    def is_identity(self) -> bool:
        """True when controller and model both read exactly the state ``x``."""
        full = tuple(range(self.state_dim))
        return not self.angle_dims and self.policy_dims == full and self.model_dims == full

    @classmethod
    def identity(cls, state_dim: int) -> StateFeatures:
        """No angles: the controller reads ``x`` and the GP ``[x, u]``."""
        return cls(state_dim)

    @classmethod
    def from_pilco_matlab(
        cls,
        state_dim: int,
        angi: Sequence[int] = (),
        poli: Sequence[int] | None = None,
        dyni: Sequence[int] | None = None,
    ) -> StateFeatures:
        """The features of a pilco-matlab scenario from its 1-based ``plant.angi``,
        ``plant.poli`` and ``plant.dyni`` (indices into gTrig's interleaved augmented state
        ``[x, sin θ_1, cos θ_1, …]``).

        The returned ``policy_dims`` and ``model_dims`` select the same features in the same
        order, so pilco-matlab's policy parameters (``policy.p.inputs``) and GP training inputs
        carry over column for column. ``None`` keeps safe_pilco's default.

        Example:
            >>> # cart-double-pendulum: x = [x, ẋ, θ̇₁, θ̇₂, θ₁, θ₂], angi = [5 6]
            >>> f = StateFeatures.from_pilco_matlab(6, [5, 6], poli=[1, 2, 3, 4, 7, 8, 9, 10])
            >>> f.angle_dims, f.policy_dims  # [sin θ₁, cos θ₁, sin θ₂, cos θ₂] -> 6, 8, 7, 9
            ((4, 5), (0, 1, 2, 3, 6, 8, 7, 9))
        """
        D = int(state_dim)
        for a in angi:
            if int(a) != a or not 1 <= a <= D:
                raise ValueError(f"angi: expected 1-based indices in [1, {D}], got {list(angi)}")
        order = _pilco_matlab_order(D, len(angi))
        size = D + 2 * len(angi)

        def convert(indices: Sequence[int] | None, name: str) -> tuple[int, ...] | None:
            if indices is None:
                return None
            if any(int(i) != i or not 1 <= i <= size for i in indices):
                raise ValueError(
                    f"{name}: expected 1-based indices in [1, {size}] of pilco-matlab's "
                    f"augmented state, got {list(indices)}"
                )
            return tuple(order[int(i) - 1] for i in indices)

        return cls(
            D,
            tuple(int(a) - 1 for a in angi),
            convert(poli, "poli"),
            convert(dyni, "dyni"),
        )

    def pilco_matlab_order(self) -> tuple[int, ...]:
        """``(D + 2K,)`` indices with ``φ_pilco-matlab = φ[..., order]``: entry ``j`` is where
        the ``j``-th (0-based) feature of pilco-matlab's interleaved ``[x, sin θ_1, cos θ_1,
        …, sin θ_K, cos θ_K]`` sits in safe_pilco's ``[x, sin θ_1, …, sin θ_K, cos θ_1, …]``.

        Example:
            >>> StateFeatures(3, angle_dims=(1, 2)).pilco_matlab_order()
            (0, 1, 2, 3, 5, 4, 6)
        """
        return _pilco_matlab_order(self.state_dim, len(self.angle_dims))

    def features(self, x: Tensor) -> Tensor:
        """``φ(x) = [x, sin θ, cos θ]: (..., D + 2K)`` for states ``x: (..., D)``."""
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
        """``E[φ]: (..., D+2K)``, ``Cov[φ]: (..., D+2K, D+2K)``, ``Cov[x, φ]: (..., D, D+2K)``
        for ``x ~ N(mean, cov)`` (``mean: (..., D)``, ``cov: (..., D, D)``), exact
        (:func:`~safe_pilco.moments.trig.trig_moments`)."""
        if not self.angle_dims:
            return mean, cov, cov
        return trig_moments(mean, cov, self.angle_dims)


def _pilco_matlab_order(state_dim: int, num_angles: int) -> tuple[int, ...]:
    D, K = state_dim, num_angles
    interleaved = [D + k + K * c for k in range(K) for c in (0, 1)]  # sin θ_k, cos θ_k
    return tuple(range(D)) + tuple(interleaved)


def select(mean: Tensor, cov: Tensor, dims: Sequence[int]) -> tuple[Tensor, Tensor]:
    """Marginal ``N(mean[dims], cov[dims, dims])`` of the coordinates ``dims`` of
    ``N(mean, cov)``: ``(..., len(dims))`` and ``(..., len(dims), len(dims))``.

    Example:
        >>> import torch
        >>> m = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        >>> S = torch.tensor([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]], dtype=torch.float64)
        >>> mean, cov = select(m, S, [2, 0])
        >>> mean.tolist(), cov.tolist()
        ([3.0, 1.0], [[3.0, 0.2], [0.2, 1.0]])
    """
    idx = list(dims)
    return mean[..., idx], cov[..., idx, :][..., :, idx]
