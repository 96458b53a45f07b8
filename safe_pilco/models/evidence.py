"""Log evidence of D independent SE-ARD GPs on shared inputs, with its analytic gradient.

For output ``a`` with targets ``y_a: (n,)``, ``K_a = K_f,a + σ²_a I`` and
``k_f,a(x, x') = σ²_f,a exp(-½ Σ_e (x_e - x'_e)² / ℓ²_ae)``:

    log p(y_a) = -½ y_aᵀ K_a⁻¹ y_a - ½ log |K_a| - n/2 log 2π.

Gradient (Rasmussen & Williams 2006, eq. 5.9), with ``α_a = K_a⁻¹ y_a`` and
``W_a = ½ (α_a α_aᵀ - K_a⁻¹)``, so that ``∂ log p / ∂K_a = W_a``:

    ∂/∂σ²_a        = tr W_a
    ∂/∂log σ²_f,a  = Σ_ij (W_a ∘ K_f,a)_ij
    ∂/∂log ℓ_ae    = ℓ_ae⁻² Σ_ij (W_a ∘ K_f,a)_ij (x_ie - x_je)²
                   = 2 ℓ_ae⁻² (Σ_i r_ai x²_ie - x_eᵀ (W_a ∘ K_f,a) x_e),  r_a = (W_a ∘ K_f,a) 1

(``x`` centred: the kernel is translation invariant, and centring keeps the two sums small).

Autograd through the Cholesky factorisation computes the same gradient with several more
``O(n³)`` triangular solves and products per output; this backward needs one
``cholesky_inverse`` per output and ``O(n² E)`` elementwise work and matrix products.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from ..linalg import jittered_cholesky
from ..moments.se import se_ard_kernel


def se_log_evidence(
    X: Tensor,
    Y: Tensor,
    log_lengthscales: Tensor,
    log_signal_variance: Tensor,
    noise_variance: Tensor,
    *,
    name: str = "GP kernel matrix",
) -> Tensor:
    """Log evidence ``log N(y_a | 0, K_f,a + σ²_a I)`` of each output, differentiable in the
    hyperparameters by the analytic gradient above.

    Args:
        X: ``(n, E)`` training inputs (not differentiated).
        Y: ``(n, D)`` training targets (not differentiated).
        log_lengthscales: ``(D, E)`` ``log ℓ``.
        log_signal_variance: ``(D,)`` ``log σ²_f``.
        noise_variance: ``(D,)`` ``σ²`` (positive).
        name: what the kernel matrices are called in the warning or :class:`NumericalError` of
            :func:`~safe_pilco.linalg.jittered_cholesky`, which factorises them when the plain
            Cholesky fails (the gradient then includes the jitter's dependence on the diagonal).

    Returns:
        ``(D,)`` log evidence per output.
    """
    return _SELogEvidence.apply(X, Y, log_lengthscales, log_signal_variance, noise_variance, name)


class _SELogEvidence(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        X: Tensor,
        Y: Tensor,
        log_ell: Tensor,
        log_sf2: Tensor,
        noise: Tensor,
        name: str,
    ) -> Tensor:
        n = X.shape[0]
        inv_ell = (-log_ell).exp()
        k_f = se_ard_kernel(X, X, inv_ell, log_sf2)  # (D, n, n)
        K = k_f + noise[:, None, None] * torch.eye(n, dtype=k_f.dtype, device=k_f.device)
        chol, info = torch.linalg.cholesky_ex(K)
        jitter = 0.0
        if bool((info > 0).any()):
            chol, jitter = jittered_cholesky(K, name=name)
        del K
        targets = Y.T.contiguous()  # (D, n)
        alpha = torch.cholesky_solve(targets[..., None], chol).squeeze(-1)  # (D, n)
        fit = -0.5 * (targets * alpha).sum(-1)
        log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        ctx.save_for_backward(X, chol, alpha, k_f, inv_ell, noise)
        ctx.jitter = jitter
        return fit - log_det - 0.5 * n * math.log(2.0 * math.pi)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            raise RuntimeError(
                "se_log_evidence: gradients with respect to X and Y are not implemented (only "
                "the hyperparameters are differentiated)"
            )
        X, chol, alpha, k_f, inv_ell, noise = ctx.saved_tensors
        # W = ½ g (α αᵀ - K⁻¹), with the incoming gradient g of each output folded in
        W = torch.cholesky_inverse(chol)
        W.neg_().add_(alpha[..., :, None] * alpha[..., None, :]).mul_(0.5 * grad[:, None, None])
        trace = W.diagonal(dim1=-2, dim2=-1).sum(-1)  # (D,)
        M = W.mul_(k_f)  # W ∘ K_f, in place: W is not needed any more
        g_log_sf2 = M.sum((-2, -1))
        g_noise = trace
        if ctx.jitter:
            # K_j = K + c s I with s = mean(diag K) = mean(diag K_f) + σ²: dK_j adds c ds I
            mean_diag_f = k_f.diagonal(dim1=-2, dim2=-1).mean(-1)
            g_log_sf2 = g_log_sf2 + ctx.jitter * trace * mean_diag_f
            g_noise = g_noise + ctx.jitter * trace
        xc = X - X.mean(0)
        row = M.sum(-1)  # (D, n)
        lin = row @ xc.square()  # (D, E): Σ_i r_i x_ie²
        quad = (xc * (M @ xc)).sum(-2)  # (D, E): x_eᵀ M x_e
        g_log_ell = 2.0 * (lin - quad) * inv_ell.square()
        return None, None, g_log_ell, g_log_sf2, g_noise.to(noise), None
