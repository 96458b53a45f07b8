"""PILCO's propagation as a single fused CPU operation (optional fast path).

:func:`fused_rollout` computes what ``T`` calls of :func:`safe_pilco.pilco.propagate_step`
compute for an RBF-network (SE-ARD) controller with ``sin``/``sat`` saturation or none and an
SE-ARD GP dynamics model, reading the state itself or its features ``φ = [x, sin θ, cos θ]``
(:class:`~safe_pilco.policy.features.StateFeatures`) — per step the features' moments, controller moment
matching, squashing, the joint feature-action Gaussian, the GP moment matching and the state
update — in one C++ forward pass (``_se_moments.cpp``: ``pilco_rollout_forward``) with a
hand-derived backward pass through time (``pilco_rollout_backward``); :func:`fused_propagate_step`
is its one-step case.
At ``n <= 300`` training points a composed torch step is mostly per-operation overhead (~500
operations forward and as many backward); this is one autograd node for the whole horizon.

The composed path stays the reference (tests compare values and gradients) and the fallback:
:func:`fused_propagate_step` returns ``None`` wherever the fused operation does not apply (not
an RBF controller, not CPU float32/float64, a differentiable or batched ``inv_k``, a batched GP,
inputs that do not match the features) or the kernel setting says not to
(:func:`safe_pilco.settings.use_fused`, read once per call in :func:`_flatten`: ``"torch"``, or
``"auto"`` where the kernel cannot be built; ``"fused"`` then raises
:class:`~safe_pilco.errors.KernelUnavailable`). :func:`controller_rollout` and
:func:`controller_step` take the controller's prepared moment matcher and find out whether it is
an RBF network (:func:`step_spec`): the entry points of ``PILCO.propagate`` and
``propagate_step``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .. import settings as _settings
from . import fused as _fused
from . import se as _se
from .se import SETerms

if TYPE_CHECKING:
    from ..policy.features import StateFeatures

_SQUASH_CODES = {None: 0, "sin": 1, "sat": 2}

#: ``spec(mean) -> (controller_terms, amplitude, squash)``: an RBF network's moment matcher as
#: the fused operation reads it (the ``se_step_spec`` its :meth:`moment_matcher` carries).
StepSpec = Callable[[Tensor], tuple[SETerms, Tensor | None, str | None]]


def step_spec(controller_moments: object) -> StepSpec | None:
    """The fused operation's view of a controller's prepared moment matcher (the one place that
    reads its ``se_step_spec`` attribute, set by the RBF controller and kept by the saturating
    wrapper); ``None`` for a controller the operation does not cover.

    Example:
        >>> from safe_pilco.policy.controllers import LinearController, RBFController
        >>> print(step_spec(LinearController(1, 1).moment_matcher()))  # not covered
        None
        >>> spec = step_spec(RBFController(1, 1, 2, max_action=1.0).moment_matcher())
        >>> terms, amplitude, squash = spec(torch.zeros(1, dtype=torch.float64))
        >>> type(terms).__name__, amplitude.tolist(), squash
        ('SETerms', [1.0], 'sin')
    """
    return getattr(controller_moments, "se_step_spec", None)


def controller_rollout(
    controller_moments: object,
    mean: Tensor,
    cov: Tensor,
    model_terms: SETerms,
    horizon: int,
    features: StateFeatures | None = None,
) -> tuple[Tensor, Tensor, Tensor] | None:
    """:func:`fused_rollout` of the controller whose prepared moment matcher is
    ``controller_moments``; ``None`` where the operation does not apply or is not to run.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import RBFController
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # GP inputs [x, u], targets Δ
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]), lengthscales=[[1.0, 1.0]], signal_variance=0.1)
        >>> ctrl = RBFController(1, 1, centres=[[0.0], [0.5]], targets=[[0.2], [-0.3]], lengthscales=[0.7],
        ...                      max_action=1.0)  # u = sin(π(x)), |u| <= 1
        >>> matcher = ctrl.moment_matcher()
        >>> m, S = torch.tensor([0.3], dtype=torch.float64), 0.01 * torch.eye(1, dtype=torch.float64)
        >>> from safe_pilco.moments import fused
        >>> with settings.kernel("auto"):
        ...     built = fused.is_built()  # a finished build to load, or none: never a build here
        >>> with settings.kernel("torch"):  # the setting says not to run it
        ...     print(controller_rollout(matcher, m, S, gp.posterior_terms(), 3))
        None
        >>> with settings.kernel("auto" if built else "torch"):
        ...     out = controller_rollout(matcher, m, S, gp.posterior_terms(), 3)
        >>> out is None or [tuple(t.shape) for t in out] == [(4, 1), (4, 1, 1), (3,)]  # T = 3
        True
    """
    spec = step_spec(controller_moments)
    if spec is None:
        return None
    ctrl_terms, amplitude, kind = spec(mean)
    return fused_rollout(mean, cov, ctrl_terms, amplitude, kind, model_terms, horizon, features)


def controller_step(
    controller_moments: object,
    mean: Tensor,
    cov: Tensor,
    model_terms: SETerms,
    features: StateFeatures | None = None,
) -> tuple[Tensor, Tensor, Tensor] | None:
    """:func:`fused_propagate_step` of the controller whose prepared moment matcher is
    ``controller_moments``; ``None`` where the operation does not apply or is not to run.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import RBFController
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # GP inputs [x, u], targets Δ
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]), lengthscales=[[1.0, 1.0]], signal_variance=0.1)
        >>> ctrl = RBFController(1, 1, centres=[[0.0], [0.5]], targets=[[0.2], [-0.3]], lengthscales=[0.7],
        ...                      max_action=1.0)  # u = sin(π(x)), |u| <= 1
        >>> matcher = ctrl.moment_matcher()
        >>> m, S = torch.tensor([0.3], dtype=torch.float64), 0.01 * torch.eye(1, dtype=torch.float64)
        >>> from safe_pilco.moments import fused
        >>> with settings.kernel("auto"):
        ...     built = fused.is_built()  # a finished build to load, or none: never a build here
        >>> from safe_pilco.pilco import propagate_step
        >>> with settings.kernel("torch"):
        ...     m1, S1 = propagate_step(m, S, matcher, gp.posterior_terms())  # the composed reference
        >>> with settings.kernel("auto" if built else "torch"):
        ...     out = controller_step(matcher, m, S, gp.posterior_terms())
        >>> out is None or (bool(torch.allclose(out[0], m1)) and bool(torch.allclose(out[1], S1)))
        True
    """
    spec = step_spec(controller_moments)
    if spec is None:
        return None
    ctrl_terms, amplitude, kind = spec(mean)
    return fused_propagate_step(mean, cov, ctrl_terms, amplitude, kind, model_terms, features)


def _flatten(
    mean: Tensor,
    cov: Tensor,
    controller_terms: SETerms,
    amplitude: Tensor | None,
    squash: str | None,
    model_terms: SETerms,
    features: StateFeatures | None,
) -> tuple[tuple[int, ...], list[Tensor | None], tuple[list[int], list[int], list[int]]] | None:
    """The operation's tensor arguments (batch flattened to ``L``), the batch shape and the
    features ``(angle_dims, policy_dims, model_dims)`` (empty lists: the state itself), or
    ``None`` where the operation does not apply or the kernel setting says not to run it."""
    if squash not in _SQUASH_CODES:
        return None
    c, g = controller_terms, model_terms
    if c.inv_k is not None or (
        g.inv_k is not None and (g.inv_k.requires_grad or g.inv_k.dim() != 3)
    ):
        return None
    model_tensors = (g.inputs, g.inv_lengthscales, g.log_signal_variance, g.beta)
    if any(t.dim() != d for t, d in zip(model_tensors, (2, 2, 1, 2), strict=True)):
        return None  # a batch of models
    ctrl_tensors = (c.inputs, c.inv_lengthscales, c.log_signal_variance, c.beta)
    if not _fused.supports(mean, cov, *ctrl_tensors, *model_tensors, g.inv_k, amplitude):
        return None
    D, F = mean.shape[-1], c.inv_lengthscales.shape[-2]
    if features is None or features.is_identity:
        dims: tuple[list[int], list[int], list[int]] = ([], [], [])
        n_pol, n_mod = D, D
    else:
        if features.state_dim != D:
            return None
        dims = (
            list(features.angle_dims),
            list(features.policy_dims or ()),
            list(features.model_dims or ()),
        )
        n_pol, n_mod = len(dims[1]), len(dims[2])
    if g.inputs.shape[-1] != n_mod + F or c.inputs.shape[-1] != n_pol:
        return None
    if not _settings.use_fused():  # the dispatch point of the step and the rollout
        return None
    lead, flat = _se.flatten_batch(mean, cov, c)
    model = (g.inputs[None], g.inv_lengthscales[None], g.log_signal_variance[None], g.beta[None])
    args: list[Tensor | None] = list(flat)
    args.append(mean.new_empty(0) if amplitude is None else amplitude.contiguous())
    args += [t if t.is_contiguous() else t.contiguous() for t in model]
    args.append(None if g.inv_k is None else g.inv_k.detach())
    return lead, args, dims


def fused_propagate_step(
    mean: Tensor,
    cov: Tensor,
    controller_terms: SETerms,
    amplitude: Tensor | None,
    squash: str | None,
    model_terms: SETerms,
    features: StateFeatures | None = None,
) -> tuple[Tensor, Tensor, Tensor] | None:
    """One step ``N(m, S) -> N(m', S')`` by the fused operation, or ``None`` where it does not
    apply.

    Args:
        mean: ``(..., D)``, cov: ``(..., D, D)`` state distribution at ``t - 1``.
        controller_terms: the RBF network as a GP mean (:class:`SETerms` with ``F`` outputs and
            ``D`` inputs, or ``len(policy_dims)`` with features; ``inv_k=None``); tensors may
            carry leading batch dims that broadcast with ``mean`` (a batch of controllers).
        amplitude: ``(F,)`` maximal action of the saturation, or ``None`` without one.
        squash: ``"sin"``, ``"sat"`` or ``None`` (no saturation).
        model_terms: the dynamics GP's :class:`SETerms` (inputs ``[x, u]``, or
            ``[φ[model_dims], u]`` with features; ``D`` outputs), no batch dims.
        features: the state features the controller and the GP read (default: the state).

    Returns:
        ``(m', S', bad)``: ``(..., D)``, ``(..., D, D)`` (symmetrised) and ``bad: (...)`` bool,
        true where ``S'`` has no Cholesky factor (the caller applies
        :func:`~safe_pilco.pilco.psd_guard`).

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import RBFController
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # GP inputs [x, u], targets Δ
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]), lengthscales=[[1.0, 1.0]], signal_variance=0.1)
        >>> ctrl = RBFController(1, 1, centres=[[0.0], [0.5]], targets=[[0.2], [-0.3]], lengthscales=[0.7],
        ...                      max_action=1.0)  # u = sin(π(x)), |u| <= 1
        >>> matcher = ctrl.moment_matcher()
        >>> m, S = torch.tensor([0.3], dtype=torch.float64), 0.01 * torch.eye(1, dtype=torch.float64)
        >>> from safe_pilco.moments import fused
        >>> with settings.kernel("auto"):
        ...     built = fused.is_built()  # a finished build to load, or none: never a build here
        >>> terms, amplitude, squash = ctrl.moment_matcher().se_step_spec(m)
        >>> print(fused_propagate_step(m, S, terms, amplitude, "tanh", gp.posterior_terms()))  # no such squash
        None
        >>> with settings.kernel("auto" if built else "torch"):
        ...     out = fused_propagate_step(m, S, terms, amplitude, squash, gp.posterior_terms())
        >>> out is None or ([tuple(t.shape) for t in out] == [(1,), (1, 1), ()] and not bool(out[2]))
        True
    """
    out = fused_rollout(mean, cov, controller_terms, amplitude, squash, model_terms, 1, features)
    if out is None:
        return None
    means, covs, bad = out
    return means[..., 1, :], covs[..., 1, :, :], bad[..., 0]


class _PilcoRollout(torch.autograd.Function):
    """``(m_0, S_0) -> (m_t, S_t)_{t=0..T}`` in one C++ call, with the backward pass through time
    in one call (the per-step saved tensors stay in C++, held by this node until the graph is
    freed). Inputs flattened (see :func:`_flatten`): ``mean, cov``, 4 controller terms, the
    amplitude, 4 model terms, ``inv_k``, the squashing code, the horizon and the features
    (``angle_dims, policy_dims, model_dims`` as lists; empty: the state itself).

    Backward of a step (``_se_moments.cpp``'s steps in reverse), with ``φ`` the features
    (``m_φ, S_φ``, ``C_x = Cov[x, φ]``), ``P``/``M`` the controller's/model's dims and
    ``C_xz = Cov[x, z] = [C_x[:, M], C_x[:, P] C_u]`` (``= Z[:D, :]`` without features):
    ``S' = sym(S + S_Δ + C + Cᵀ)`` with ``C = C_xz C_Δ`` gives ``S̄_Δ = sym(S̄')``,
    ``C̄_Δ = C_xzᵀ 2 sym(S̄')`` and ``C̄_xz = 2 sym(S̄') C_Δᵀ``; the model's moment-matching
    backward gives ``z̄, Z̄``; ``Z = [[S_φ[M, M], S_φ[M, P] C_u], [·, S_u]]`` and ``C_xz`` split
    into ``S̄_φ``, ``C̄_x``, ``C̄_u`` and ``S̄_u``; ``C_u = C̃ diag(g)`` with
    ``g = E[squash'(ũ)]``; the squashing backward gives ``ū, Ū`` of the pre-squash action; the
    controller's moment-matching backward gives ``m̄_φ[P], S̄_φ[P, P]`` and the controller's
    parameter gradients; the sine/cosine moments' backward (:mod:`~safe_pilco.moments.trig`'s
    formulas differentiated) takes ``m̄_φ, S̄_φ, C̄_x`` to ``m̄, S̄``. Through time,
    ``m̄_{t-1}, S̄_{t-1}`` are those plus the gradients of ``m_{t-1}, S_{t-1}`` themselves.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx,
        mean,
        cov,
        cX,
        cil,
        clsf,
        cbeta,
        amp,
        gX,
        gil,
        glsf,
        gbeta,
        inv_k,
        squash_code,
        horizon,
        angle_dims,
        policy_dims,
        model_dims,
    ):
        need = ctx.needs_input_grad
        need_ctrl, need_model = any(need[2:6]), any(need[7:11])
        need_grad = any(need[:2]) or need_ctrl or need_model
        means, covs, bad, state = _fused.call_op(
            "pilco_rollout_forward",
            mean,
            cov,
            cX,
            cil,
            clsf,
            cbeta,
            amp,
            squash_code,
            gX,
            gil,
            glsf,
            gbeta,
            mean.new_empty(0) if inv_k is None else inv_k,
            horizon,
            angle_dims,
            policy_dims,
            model_dims,
            need_grad,
            need_ctrl,
            need_model,
        )
        if need_grad:
            ctx.save_for_backward(cX, cil, clsf, cbeta, amp, gX, gil, glsf, gbeta)
            ctx.state = state
        ctx.squash_code = squash_code
        ctx.need_ctrl, ctx.need_model = need_ctrl, need_model
        ctx.mark_non_differentiable(bad)
        return means, covs, bad

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_means, g_covs, _g_bad):  # type: ignore[override]
        cX, cil, clsf, cbeta, amp, gX, gil, glsf, gbeta = ctx.saved_tensors
        grads = _fused.call_op(
            "pilco_rollout_backward",
            ctx.state,
            cX,
            cil,
            clsf,
            cbeta,
            amp,
            ctx.squash_code,
            gX,
            gil,
            glsf,
            gbeta,
            g_means.contiguous(),
            g_covs.contiguous(),
            ctx.need_ctrl,
            ctx.need_model,
        )
        need = ctx.needs_input_grad
        g = [gr if need[i] else None for i, gr in enumerate(grads[:6])]
        g_model = [gr if need[7 + i] else None for i, gr in enumerate(grads[6:])]
        # no gradient for the amplitude, inv_k, the squashing code, the horizon and the features
        return (*g, None, *g_model, None, None, None, None, None, None)


def fused_rollout(
    mean: Tensor,
    cov: Tensor,
    controller_terms: SETerms,
    amplitude: Tensor | None,
    squash: str | None,
    model_terms: SETerms,
    horizon: int,
    features: StateFeatures | None = None,
) -> tuple[Tensor, Tensor, Tensor] | None:
    """``horizon`` steps of :func:`fused_propagate_step` in one operation, or ``None`` where it
    does not apply (arguments as there).

    Returns:
        ``(means, covs, bad)``: ``(..., T+1, D)``, ``(..., T+1, D, D)`` (index 0 the initial
        distribution) and ``bad: (..., T)`` bool, true where a step's covariance has no Cholesky
        factor (the caller then takes the per-step path, which applies
        :func:`~safe_pilco.pilco.psd_guard`). A failed Cholesky inside a step raises
        :class:`torch.linalg.LinAlgError` naming the step.

    Example:
        >>> import torch
        >>> from safe_pilco import settings
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import RBFController
        >>> x = torch.linspace(-1, 1, 10, dtype=torch.float64)
        >>> Z = torch.stack([x, -0.5 * x], -1)  # GP inputs [x, u], targets Δ
        >>> gp = MGPR(Z, torch.sin(Z[:, :1]), lengthscales=[[1.0, 1.0]], signal_variance=0.1)
        >>> ctrl = RBFController(1, 1, centres=[[0.0], [0.5]], targets=[[0.2], [-0.3]], lengthscales=[0.7],
        ...                      max_action=1.0)  # u = sin(π(x)), |u| <= 1
        >>> matcher = ctrl.moment_matcher()
        >>> m, S = torch.tensor([0.3], dtype=torch.float64), 0.01 * torch.eye(1, dtype=torch.float64)
        >>> from safe_pilco.moments import fused
        >>> with settings.kernel("auto"):
        ...     built = fused.is_built()  # a finished build to load, or none: never a build here
        >>> from safe_pilco.pilco import propagate_step
        >>> terms, amplitude, squash = matcher.se_step_spec(m)
        >>> means, covs = [m], [S]
        >>> with settings.kernel("torch"):  # three composed steps, the reference
        ...     for _ in range(3):
        ...         mean, cov = propagate_step(means[-1], covs[-1], matcher, gp.posterior_terms())
        ...         means, covs = means + [mean], covs + [cov]
        ...     print(fused_rollout(m, S, terms, amplitude, squash, gp.posterior_terms(), 3))
        None
        >>> with settings.kernel("auto" if built else "torch"):
        ...     out = fused_rollout(m, S, terms, amplitude, squash, gp.posterior_terms(), 3)
        >>> out is None or (bool(torch.allclose(out[0], torch.stack(means)))
        ...                 and bool(torch.allclose(out[1], torch.stack(covs))) and not bool(out[2].any()))
        True
    """
    flat = _flatten(mean, cov, controller_terms, amplitude, squash, model_terms, features)
    if flat is None:
        return None
    lead, args, dims = flat
    D = mean.shape[-1]
    means, covs, bad = _PilcoRollout.apply(*args, _SQUASH_CODES[squash], int(horizon), *dims)
    T1 = int(horizon) + 1
    return (
        means.reshape(*lead, T1, D),
        covs.reshape(*lead, T1, D, D),
        bad.reshape(*lead, T1 - 1).bool(),
    )
