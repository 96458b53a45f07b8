r"""The GP's one-step prediction in raw state units, linearised by autograd (filter and MPC model).

The learning loop's GP works on normalised states and predicts the change of state over one
decision; the run-time safety filter (:mod:`safe_pilco.safety.filter`) and the GP-MPC
(:mod:`safe_pilco.safety.mpc`) need the prediction in raw units, at deterministic states and
actions, with the Jacobians of its mean. :class:`GPStepModel` is that view of a fitted
:class:`~safe_pilco.models.MGPR`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..policy.features import StateFeatures
from ..transforms import StateNormalizer
from .mgpr import MGPR

__all__ = ["GPStepModel"]


class GPStepModel:
    """The GP's one-step prediction in raw units, with Jacobians by autograd.

    The loop's GP works on normalised states ``z = (x - offset)/scale`` and reads the input
    ``[φ(z)[model_dims], u]`` (raw actions); it predicts ``Δz = z' - z`` where ``z'`` is the state
    at the next decision time. In raw units the prediction is

    ``mean = x + scale ∘ E[Δz]``, ``var = scale² ∘ (Var[Δz] + σ²_n)`` (diagonal: the outputs are
    independent GPs; ``σ²_n`` only with ``include_noise``).

    Args:
        model: the :class:`~safe_pilco.models.MGPR` (``E = len(model_dims) + F`` inputs, ``D``
            outputs).
        normalizer: the state normalisation (default: identity).
        features: the GP's input features (default: the identity on the state).
        include_noise: add the GP's observation-noise variance to the predictive variance.

    Example:
        >>> from safe_pilco.models import MGPR, GPStepModel
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(30, 3, generator=gen, dtype=torch.float64) - 1  # [x (D=2), u (F=1)]
        >>> step = GPStepModel(MGPR(xu, 0.1 * xu[:, 2:].expand(30, 2)))
        >>> step.state_dim, step.action_dim
        (2, 1)
        >>> mean, var = step.predict(torch.zeros(5, 2), torch.zeros(5, 1))  # batch (5,)
        >>> tuple(mean.shape), tuple(var.shape)
        ((5, 2), (5, 2))
        >>> mean, var, dmean_dx, dmean_du = step.linearize(torch.zeros(3, 2), torch.zeros(3, 1))
        >>> tuple(dmean_dx.shape), tuple(dmean_du.shape)
        ((3, 2, 2), (3, 2, 1))
    """

    def __init__(
        self,
        model: MGPR,
        normalizer: StateNormalizer | None = None,
        features: StateFeatures | None = None,
        *,
        include_noise: bool = True,
    ) -> None:
        D = model.output_dim
        self.model = model
        self.normalizer = normalizer or StateNormalizer.identity(D)
        self.features = features or StateFeatures.identity(D)
        if self.normalizer.state_dim != D or self.features.state_dim != D:
            raise ValueError(
                f"normalizer, features: expected state dimension {D} (the model's outputs), got "
                f"{self.normalizer.state_dim} and {self.features.state_dim}"
            )
        n_state_inputs = len(self.features.model_dims)  # type: ignore[arg-type]
        self.action_dim = model.input_dim - n_state_inputs
        if self.action_dim < 1:
            raise ValueError(
                f"model: expected {n_state_inputs} state inputs plus at least one action input, "
                f"got input dimension {model.input_dim}"
            )
        self.state_dim = D
        self.include_noise = bool(include_noise)

    def _forward(self, x: Tensor, u: Tensor, with_var: bool = True) -> tuple[Tensor, Tensor | None]:
        """Raw next-state mean and variance for ``x: (B, D)``, ``u: (B, F)`` (differentiable).

        The mean is evaluated from the model's cached posterior terms, ``E[Δz_a] = k_a(x̃)ᵀ β_a``
        (differentiable in ``x`` and ``u``); the variance is :meth:`MGPR.predict`'s (no gradient).
        """
        terms = self.model.posterior_terms()
        z = self.normalizer.normalize(x)
        inp = self.features.model_input(z, u)  # (B, E)
        diff = (inp[None, :, None, :] - terms.inputs[None, None, :, :]) * (
            terms.inv_lengthscales[:, None, None, :]
        )  # (D, B, n, E)
        k = torch.exp(terms.log_signal_variance[:, None, None] - 0.5 * diff.square().sum(-1))
        mean_dz = (k * terms.beta[:, None, :]).sum(-1).T  # (B, D)
        scale = self.normalizer.scale.to(x)
        mean = x + scale * mean_dz
        if not with_var:
            return mean, None
        with torch.no_grad():
            # the latent variance by MGPR.predict (triangular solves: no cancellation error)
            var_dz = self.model.predict(inp.detach())[1]
            if self.include_noise:
                var_dz = var_dz + self.model.noise_variance.detach().to(x)
        return mean, scale.square() * var_dz

    def predict(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """``mean: (..., D)`` and ``var: (..., D)`` of the next raw state.

        Args:
            state: ``(..., D)`` raw states; action: ``(..., F)`` raw actions.
        """
        x, u = self._inputs(state, action)
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x = x.expand(*batch, self.state_dim).reshape(-1, self.state_dim)
        u = u.expand(*batch, self.action_dim).reshape(-1, self.action_dim)
        with torch.no_grad():
            mean, var = self._forward(x, u)
        assert var is not None
        return mean.reshape(*batch, -1), var.reshape(*batch, -1)

    def linearize(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Prediction and Jacobians of the mean at ``state: (B, D)``, ``action: (B, F)``.

        Returns:
            mean ``(B, D)``, var ``(B, D)``, ``∂mean/∂x: (B, D, D)``, ``∂mean/∂u: (B, D, F)``
            (rows: outputs), by torch autograd. The batch rows are independent, so the
            vector-Jacobian products with the ``D`` unit vectors (one batched backward pass)
            give the Jacobians of all rows.
        """
        x, u = self._inputs(state, action)
        if x.dim() != 2 or u.shape != (x.shape[0], self.action_dim):
            raise ValueError(
                f"state, action: expected shapes (B, {self.state_dim}) and (B, "
                f"{self.action_dim}), got {tuple(x.shape)} and {tuple(u.shape)}"
            )
        x = x.detach().requires_grad_(True)
        u = u.detach().requires_grad_(True)
        D = self.state_dim
        with torch.enable_grad():
            mean, var = self._forward(x, u)
            basis = torch.eye(D, dtype=mean.dtype)[:, None, :].expand(D, *mean.shape)
            jx, ju = torch.autograd.grad(mean, (x, u), basis, is_grads_batched=True)
        assert var is not None
        return mean.detach(), var, jx.transpose(0, 1), ju.transpose(0, 1)

    def _inputs(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        dtype = self.model.X.dtype
        x = torch.as_tensor(state, dtype=dtype)
        u = torch.as_tensor(action, dtype=dtype)
        if x.shape[-1:] != (self.state_dim,):
            raise ValueError(f"state: expected shape (..., {self.state_dim}), got {tuple(x.shape)}")
        if u.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"action: expected shape (..., {self.action_dim}), got {tuple(u.shape)}"
            )
        return x, u
