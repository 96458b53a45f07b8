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
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .._validation import check_exact_dims, check_last_dims
from ..linalg import jittered_cholesky
from ..moments.se import se_ard_kernel


def _check_shapes(
    X: Tensor, Y: Tensor, log_ell: Tensor, log_sf2: Tensor, noise: Tensor, Z: Tensor | None = None
) -> None:
    """The shape contract of the evidence functions: ``ValueError`` naming the argument."""
    check_exact_dims(X, "X", (None, None), "(n, E)")
    n, E = X.shape
    check_exact_dims(Y, "Y", (n, None), f"(n = {n}, D)")
    D = Y.shape[1]
    check_last_dims(log_ell, "log_lengthscales", (D, E), f"(..., D = {D}, E = {E})")
    batch = log_ell.shape[:-2]
    check_exact_dims(
        log_sf2, "log_signal_variance", (*batch, D), f"({', '.join(map(str, (*batch, D)))})"
    )
    check_exact_dims(noise, "noise_variance", (*batch, D), f"({', '.join(map(str, (*batch, D)))})")
    if Z is not None:
        check_exact_dims(Z, "Z", (None, E), f"(M, E = {E})")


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
        log_lengthscales: ``(..., D, E)`` ``log ℓ``; leading dims hold several settings (e.g.
            the restarts of a fit), evaluated in one batched pass.
        log_signal_variance: ``(..., D)`` ``log σ²_f``.
        noise_variance: ``(..., D)`` ``σ²`` (positive).
        name: what the kernel matrices are called in the warning or :class:`NumericalError` of
            :func:`~safe_pilco.linalg.jittered_cholesky`, which factorises them when the plain
            Cholesky fails (the gradient then includes the jitter's dependence on the diagonal).

    Returns:
        ``(..., D)`` log evidence per output.

    Example:
        >>> import math, torch
        >>> X, Y = torch.zeros(1, 1, dtype=torch.float64), torch.tensor([[2.0, 1.0]], dtype=torch.float64)
        >>> log_ell, log_sf2 = torch.zeros(2, 1, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
        >>> noise = torch.tensor([0.5, 0.5], dtype=torch.float64)
        >>> lml = se_log_evidence(X, Y, log_ell, log_sf2, noise)  # n = 1: y_a ~ N(0, σ²_f + σ²)
        >>> exact = [-0.5 * (y * y / 1.5 + math.log(2 * math.pi * 1.5)) for y in (2.0, 1.0)]
        >>> bool(torch.allclose(lml, torch.tensor(exact, dtype=torch.float64)))
        True
    """
    _check_shapes(X, Y, log_lengthscales, log_signal_variance, noise_variance)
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
        K = k_f + noise[..., None, None] * torch.eye(n, dtype=k_f.dtype, device=k_f.device)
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
        W.neg_().add_(alpha[..., :, None] * alpha[..., None, :]).mul_(0.5 * grad[..., None, None])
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


class _NeedsJitter(Exception):
    """A factorisation of the FITC evidence needed the jittered fallback (handled by the
    composed path, which autograd differentiates)."""


def fitc_log_evidence(
    X: Tensor,
    Y: Tensor,
    Z: Tensor,
    log_lengthscales: Tensor,
    log_signal_variance: Tensor,
    noise_variance: Tensor,
    jitter: float,
    composed: Callable[[], Tensor],
) -> Tensor:
    """FITC log evidence ``log N(y_a | 0, Q_a + Λ_a)`` of each output with its analytic
    gradient in the hyperparameters and the shared inducing inputs.

    Model (output ``a`` dropped): ``K_ZZ = k(Z, Z) + jitter σ²_f I = L Lᵀ``, ``U = k(Z, X)``,
    ``P = K_ZZ⁻¹ U``, ``Q = Uᵀ P``, ``λ_i = max(σ²_f - Q_ii, 0) + σ²`` and ``C = Q + Λ``
    (``σ²_f - Q_ii >= 0`` in exact arithmetic; the clamp guards round-off, and its mask ``m``
    is applied as autograd would). With ``β = C⁻¹ y``, ``G = ½ (β βᵀ - C⁻¹)`` (never formed:
    ``C⁻¹`` acts through Woodbury's identity) and ``g = m ∘ diag G``:

        ∂/∂U     = P (β βᵀ - C⁻¹) - 2 P diag(g)                       (M, n)
        ∂/∂K_ZZ  = -P G Pᵀ + P diag(g) Pᵀ                              (M, M)
        ∂/∂σ²    = tr G,   ∂/∂σ²_f (through Λ) = Σ g,

    then through the SE-ARD kernels to ``log ℓ``, ``log σ²_f`` and ``Z`` as for
    :func:`se_log_evidence`. With ``P C⁻¹ = L⁻ᵀ B⁻¹ A Λ⁻¹`` and ``P C⁻¹ Pᵀ = L⁻ᵀ (I - B⁻¹) L⁻¹``
    (``A = L⁻¹ U``, ``B = I + A Λ⁻¹ Aᵀ``), the backward needs three ``(M, M) x (M, n)``
    products per output; the rest is ``O(M³ + n M E)``.

    Args:
        X: ``(n, E)``; Y: ``(n, D)`` (not differentiated).
        Z: ``(M, E)`` inducing inputs.
        log_lengthscales: ``(D, E)``; log_signal_variance: ``(D,)``; noise_variance: ``(D,)``.
        jitter: the relative jitter on ``K_ZZ``'s diagonal.
        composed: the same evidence composed of torch operations (with the jittered Cholesky
            fallbacks), used instead when a factorisation needs extra jitter.

    Returns:
        ``(D,)`` log evidence per output.

    Example:
        >>> import torch
        >>> X = torch.linspace(-1, 1, 4, dtype=torch.float64)[:, None]
        >>> Y, noise = torch.cos(X), torch.tensor([0.01], dtype=torch.float64)
        >>> log_ell, log_sf2 = torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
        >>> def composed():  # the fallback with jitter, not needed here
        ...     raise AssertionError("no jitter needed")
        >>> fitc = fitc_log_evidence(X, Y, X, log_ell, log_sf2, noise, 0.0, composed)
        >>> bool(torch.allclose(fitc, se_log_evidence(X, Y, log_ell, log_sf2, noise)))  # Z = X: exact
        True
    """
    if log_lengthscales.dim() != 2:
        raise ValueError(
            f"log_lengthscales: expected shape (D, E) (one setting), got "
            f"{tuple(log_lengthscales.shape)}"
        )
    _check_shapes(X, Y, log_lengthscales, log_signal_variance, noise_variance, Z)
    try:
        return _FITCLogEvidence.apply(
            X, Y, Z, log_lengthscales, log_signal_variance, noise_variance, jitter
        )
    except _NeedsJitter:
        return composed()


class _FITCLogEvidence(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        X: Tensor,
        Y: Tensor,
        Z: Tensor,
        log_ell: Tensor,
        log_sf2: Tensor,
        noise: Tensor,
        jitter: float,
    ) -> Tensor:
        n, m = X.shape[0], Z.shape[0]
        inv_ell = (-log_ell).exp()
        sf2 = log_sf2.exp()
        eye = torch.eye(m, dtype=Z.dtype, device=Z.device)
        k_zz_f = se_ard_kernel(Z, Z, inv_ell, log_sf2)  # (D, M, M)
        chol_z, info = torch.linalg.cholesky_ex(k_zz_f + (jitter * sf2)[:, None, None] * eye)
        if bool((info > 0).any()):
            raise _NeedsJitter
        U = se_ard_kernel(Z, X, inv_ell, log_sf2)  # (D, M, n)
        A = torch.linalg.solve_triangular(chol_z, U, upper=False)  # L⁻¹ U
        pre = sf2[:, None] - A.square().sum(-2)  # σ²_f - Q_ii, (D, n)
        lam = pre.clamp_min(0.0) + noise[:, None]
        root = lam.rsqrt()
        A_s = A * root[:, None, :]
        chol_b, info = torch.linalg.cholesky_ex(eye + A_s @ A_s.transpose(-1, -2))
        if bool((info > 0).any()):
            raise _NeedsJitter
        y = Y.T  # (D, n)
        c = torch.linalg.solve_triangular(
            chol_b, (A_s @ (y * root)[..., None]), upper=False
        ).squeeze(-1)  # (D, M)
        quad = (y.square() / lam).sum(-1)
        log_det = lam.log().sum(-1) + 2.0 * chol_b.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        ctx.save_for_backward(X, Y, Z, inv_ell, sf2, k_zz_f, U, A, chol_z, chol_b, lam, c, pre)
        ctx.jitter = jitter
        return -0.5 * (quad - c.square().sum(-1)) - 0.5 * log_det - 0.5 * n * math.log(2 * math.pi)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            raise RuntimeError(
                "fitc_log_evidence: gradients with respect to X and Y are not implemented (only "
                "the hyperparameters and the inducing inputs are differentiated)"
            )
        X, Y, Z, inv_ell, sf2, k_zz_f, U, A, chol_z, chol_b, lam, c, pre = ctx.saved_tensors
        y = Y.T
        w = grad[:, None]  # the incoming gradient of each output, folded into G
        eye = torch.eye(Z.shape[0], dtype=Z.dtype, device=Z.device)
        l_inv = torch.linalg.solve_triangular(chol_z, eye, upper=False)  # L⁻¹, (D, M, M)
        b_inv = torch.cholesky_inverse(chol_b)
        # β = C⁻¹ y = (y - Aᵀ B⁻¹ A Λ⁻¹ y) / λ, with B⁻¹ A Λ⁻¹ y = L_B⁻ᵀ c
        b_c = torch.linalg.solve_triangular(chol_b.transpose(-1, -2), c[..., None], upper=True)
        beta = (y - (A.transpose(-1, -2) @ b_c).squeeze(-1)) / lam  # (D, n)
        # C⁻¹ = Λ⁻¹ - Λ⁻¹ Aᵀ B⁻¹ A Λ⁻¹, so P C⁻¹ = L⁻ᵀ B⁻¹ A Λ⁻¹ and P C⁻¹ Pᵀ = L⁻ᵀ (I - B⁻¹) L⁻¹
        a_l = A / lam[:, None, :]
        b_a_l = b_inv @ a_l  # B⁻¹ A Λ⁻¹, (D, M, n)
        diag_cinv = 1.0 / lam - (a_l * b_a_l).sum(-2)
        g_full = 0.5 * w * (beta.square() - diag_cinv)  # diag G, (D, n)
        g = torch.where(pre >= 0.0, g_full, torch.zeros_like(g_full))
        a_beta = (A @ beta[..., None]).squeeze(-1)  # A β = Lᵀ P β, (D, M)
        # ∂/∂U = L⁻ᵀ H with H = w (A β βᵀ - B⁻¹ A Λ⁻¹) - 2 A diag(g)
        H = b_a_l.mul_(-1.0).add_(a_beta[..., :, None] * beta[..., None, :]).mul_(w[..., None])
        H.sub_(2.0 * A * g[:, None, :])
        u_bar = l_inv.transpose(-1, -2) @ H
        del H, b_a_l, a_l
        # ∂/∂K_ZZ = L⁻ᵀ [-½ w (A β βᵀ Aᵀ - (I - B⁻¹)) + A diag(g) Aᵀ] L⁻¹
        inner = -0.5 * w[..., None] * (a_beta[..., :, None] * a_beta[..., None, :] - eye + b_inv)
        inner = inner + (A * g[:, None, :]) @ A.transpose(-1, -2)
        k_bar = l_inv.transpose(-1, -2) @ inner @ l_inv
        k_bar = 0.5 * (k_bar + k_bar.transpose(-1, -2))
        g_noise = g_full.sum(-1)
        W_u = u_bar.mul_(U)  # ∂/∂U ∘ U, in place
        W_k = k_bar * k_zz_f
        g_log_sf2 = (
            W_u.sum((-2, -1))
            + W_k.sum((-2, -1))
            + ctx.jitter * sf2 * k_bar.diagonal(dim1=-2, dim2=-1).sum(-1)
            + sf2 * g.sum(-1)
        )
        centre = X.mean(0)
        xc, zc = X - centre, Z - centre
        r_u = W_u.sum(-1)  # (D, M)
        c_u = W_u.sum(-2)  # (D, n)
        wx = W_u @ xc  # (D, M, E)
        r_k = W_k.sum(-1)  # (D, M)
        wz = W_k @ zc  # (D, M, E)
        s_u = r_u @ zc.square() + c_u @ xc.square() - 2.0 * (zc * wx).sum(-2)
        s_k = 2.0 * (r_k @ zc.square() - (zc * wz).sum(-2))
        inv_ell2 = inv_ell.square()  # (D, E)
        g_log_ell = (s_u + s_k) * inv_ell2
        g_z = -(
            inv_ell2[:, None, :] * (zc * r_u[..., None] - wx + 2.0 * (zc * r_k[..., None] - wz))
        ).sum(0)
        g_z_out = g_z if ctx.needs_input_grad[2] else None
        return None, None, g_z_out, g_log_ell, g_log_sf2, g_noise, None
