"""Exact moment matching of a GP posterior mean with the SE-ARD kernel (PILCO's ``gp0``).

Setting: D independent GP outputs on shared training inputs ``X: (n, E)``; output ``a`` has the
kernel ``k_a(x, x') = σ²_a exp(-½ (x - x')ᵀ Λ_a⁻¹ (x - x'))`` with ``Λ_a = diag(ℓ_a²)`` and the
weight vector ``β_a = (K_a + σ²_{n,a} I)⁻¹ y_a``. For a Gaussian input ``x̃ ~ N(m, S)`` the moments
of ``f(x̃)`` are available in closed form (Deisenroth 2010, sec. 2.3; Candela et al. 2003):

* mean ``μ_a = Σ_i β_ai q_ai`` with
  ``q_ai = σ²_a |S Λ_a⁻¹ + I|^{-½} exp(-½ ν_iᵀ (S + Λ_a)⁻¹ ν_i)``, ``ν_i = x_i - m``;
* input-output covariance ``Cov[x̃, f_a] = S (S + Λ_a)⁻¹ Σ_i β_ai q_ai ν_i`` (never premultiplied
  by ``S⁻¹``, which may not exist);
* ``E[f_a f_b] = β_aᵀ Q_ab β_b`` (+ ``σ²_a - tr((K_a + σ²_n I)⁻¹ Q_aa)`` on the diagonal when the
  latent posterior variance is included) with
  ``Q_ab,ij = k_a(x_i, m) k_b(x_j, m) |R|^{-½} exp(½ z_ijᵀ R⁻¹ S z_ij)``,
  ``R = S (Λ_a⁻¹ + Λ_b⁻¹) + I`` and ``z_ij = Λ_a⁻¹ ν_i + Λ_b⁻¹ ν_j``.

Implementation notes (see ``shared/reference/performance.md`` for the measurements behind them):

* ``S + Λ_a`` and ``R`` are handled in scaled, symmetric positive-definite forms
  ``B_a = Λ_a^{-½} S Λ_a^{-½} + I`` and ``R̃ = P S P + I`` with ``P = diag(Λ_a⁻¹ + Λ_b⁻¹)^{½}``
  (``|R| = |R̃|``, ``R⁻¹ S = P⁻¹ (I - R̃⁻¹) P⁻¹``), so a singular ``S`` (a linear controller makes
  the joint state-action covariance singular) is never inverted.
* Only the ``D(D+1)/2`` pairs ``a <= b`` are computed. The exponent of ``Q_ab`` is
  ``r_i + s_j + a_iᵀ T b_j`` with ``a_i = Λ_a⁻¹ν_i``, ``b_j = Λ_b⁻¹ν_j``, ``T = R⁻¹S``; it is written
  as one product ``U Vᵀ`` of ``(n, E + 2)`` factors, and the ``(n, n)`` matrices ``Q_ab`` are never
  kept: :class:`_ExpBilinearSum` reduces them on the fly, in row blocks, and because its output is
  a scalar per pair the vector-Jacobian products are accumulated in the same pass.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import settings as _settings
from . import fused as _fused

#: Upper bound on the bytes of one ``(..., P, rows, n)`` block of ``Q`` in :class:`_ExpBilinearSum`.
BLOCK_BYTES = 8 * 2**20


class _ExpBilinearSum(torch.autograd.Function):
    """``y_p = Σ_ij (β_a,pi β_b,pj - M_p,ij) exp(U_p,i · V_p,j + s_p,j)``, never storing ``(n, m)``.

    Inputs (already flattened to ``L`` leading entries): ``U: (L, P, n, k)``, ``V: (L, P, m, k)``,
    ``s: (L, P, m)``, ``beta_a: (L, P, n)``, ``beta_b: (L, P, m)`` and ``M: (Pd, n, m)`` or
    ``(L, Pd, n, m)`` for the first ``Pd`` pairs (``Pd = 0``: no ``M``). Output ``y: (L, P)``.

    With ``Q = exp(U Vᵀ + 1 sᵀ)`` and ``G = β_a β_bᵀ ∘ Q - M ∘ Q``:
    ``∂y/∂U = G V``, ``∂y/∂s = Gᵀ 1``, ``∂y/∂V = Gᵀ U``, ``∂y/∂β_a = Q β_b``, ``∂y/∂β_b = Qᵀ β_a``.
    The rank-one part is applied by scaling ``V`` and ``U`` (no ``(n, m)`` Hadamard product), so
    only the pairs with an ``M`` (the diagonal pairs of a GP model, ``M = (K + σ²I)⁻¹``) need one.
    Because ``y_p`` is a scalar, all these are accumulated in the forward pass, block by block of
    rows (each only when its input requires a gradient), and merely scaled in the backward pass:
    the exponentials are evaluated once. ``M`` is a constant (no gradient). On CPU the pass is
    done by the fused C++ kernel where :func:`safe_pilco.settings.use_fused` says so (the
    setting ``"auto"`` or ``"fused"``), else by :func:`_exp_bilinear_forward_torch`.
    """

    @staticmethod
    def forward(ctx, U, V, s, beta_a, beta_b, M):  # type: ignore[override]
        need_u, need_v, need_s, need_ba, need_bb, _ = ctx.needs_input_grad
        needs = (need_u, need_v, need_s, need_ba, need_bb)
        if _fused.supports(U, V, s, beta_a, beta_b, M) and _settings.use_fused():
            out = _fused.exp_bilinear_forward(U, V, s, beta_a, beta_b, M, *needs)
        else:
            out = _exp_bilinear_forward_torch(U, V, s, beta_a, beta_b, M, *needs)
        y, jac_u, jac_v, col_sum, jac_ba, q_t_beta_a = out
        ctx.save_for_backward(jac_u, jac_v, col_sum, jac_ba, q_t_beta_a)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_y):  # type: ignore[override]
        jac_u, jac_v, col_sum, jac_ba, jac_bb = ctx.saved_tensors
        g3 = grad_y[..., None, None]
        g2 = grad_y[..., None]
        return (
            None if jac_u is None else jac_u * g3,
            None if jac_v is None else jac_v * g3,
            None if col_sum is None else col_sum * g2,
            None if jac_ba is None else jac_ba * g2,
            None if jac_bb is None else jac_bb * g2,
            None,
        )


def _exp_bilinear_forward_torch(
    U: Tensor,
    V: Tensor,
    s: Tensor,
    beta_a: Tensor,
    beta_b: Tensor,
    M: Tensor | None,
    need_u: bool,
    need_v: bool,
    need_s: bool,
    need_ba: bool,
    need_bb: bool,
) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None, Tensor | None, Tensor | None]:
    """Pure-torch forward of :class:`_ExpBilinearSum` (the reference for the fused kernel).

    Shapes as there; returns ``(y, jac_u, jac_v, col_sum, jac_ba, q_t_beta_a)`` (``(L, P)``,
    ``∂y/∂U: (L, P, n, k)``, ``∂y/∂V: (L, P, m, k)``, ``∂y/∂s: (L, P, m)``, ``∂y/∂β_a: (L, P, n)``,
    ``∂y/∂β_b: (L, P, m)``), each Jacobian ``None`` unless its ``need_*`` flag is set. Rows are
    processed in blocks of at most :data:`BLOCK_BYTES` of ``Q``.
    """
    L, P, n, k = U.shape
    m = V.shape[-2]
    pd = 0 if M is None else M.shape[-3]
    y = U.new_zeros(L, P)
    jac_u = U.new_empty(L, P, n, k) if need_u else None
    jac_v = U.new_zeros(L, P, m, k) if need_v else None
    jac_ba = U.new_empty(L, P, n) if need_ba else None
    q_t_beta_a = U.new_zeros(L, P, m)  # Qᵀ β_a
    col_sum_m = U.new_zeros(L, pd, m)  # (M ∘ Q)ᵀ 1
    rows = max(1, min(n, BLOCK_BYTES // max(1, L * P * m * U.element_size())))
    # exponent = [U, 1] · [V, s]; the rank-one weights ride on [β_b V, β_b].
    Vst = torch.cat([V, s[..., None]], dim=-1).transpose(-1, -2)
    ones = U.new_ones(L, P, n, 1)
    Us = torch.cat([U, ones], dim=-1)
    Vb = torch.cat([V * beta_b[..., None], beta_b[..., None]], dim=-1)  # (L, P, m, k + 1)
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        q = torch.matmul(Us[:, :, start:stop], Vst).exp_()  # (L, P, rows, m)
        ba = beta_a[:, :, start:stop]
        t = torch.matmul(q, Vb)  # (L, P, rows, k + 1): [Q β_b V, Q β_b]
        y += (t[..., k] * ba).sum(-1)
        if jac_u is not None:
            jac_u[:, :, start:stop] = t[..., :k] * ba[..., None]
        if jac_ba is not None:
            jac_ba[:, :, start:stop] = t[..., k]
        u_blk = U[:, :, start:stop]
        if jac_v is not None:
            ua = torch.cat([u_blk * ba[..., None], ba[..., None]], dim=-1)
            tv = torch.matmul(q.transpose(-1, -2), ua)  # (L, P, m, k + 1)
            jac_v += tv[..., :k] * beta_b[..., None]
            q_t_beta_a += tv[..., k]
        else:
            q_t_beta_a += torch.matmul(ba[..., None, :], q)[..., 0, :]
        if pd:
            g = q[:, :pd].mul_(M[..., start:stop, :])  # M ∘ Q (q's first pairs are reused)
            col_sum_m += g.sum(-2)
            if jac_u is not None:
                jac_u[:, :pd, start:stop] -= torch.matmul(g, V[:, :pd])
            if jac_v is not None:
                jac_v[:, :pd] -= torch.matmul(g.transpose(-1, -2), u_blk[:, :pd])
    y[:, :pd] -= col_sum_m.sum(-1)
    col_sum = q_t_beta_a * beta_b
    col_sum[:, :pd] -= col_sum_m
    return (
        y,
        jac_u,
        jac_v,
        col_sum if need_s else None,
        jac_ba,
        q_t_beta_a if need_bb else None,
    )


def exp_bilinear_sum(
    U: Tensor, V: Tensor, s: Tensor, beta_a: Tensor, beta_b: Tensor, M: Tensor | None = None
) -> Tensor:
    """``y[..., p] = Σ_ij (β_a[p,i] β_b[p,j] - M[p,i,j]) exp(U[p,i,:] · V[p,j,:] + s[p,j])``.

    Shapes (leading dims ``...`` broadcast): ``U: (..., P, n, k)``, ``V: (..., P, m, k)``,
    ``s: (..., P, m)``, ``beta_a: (..., P, n)``, ``beta_b: (..., P, m)``; ``M: (Pd, n, m)`` or
    ``(..., Pd, n, m)`` applies to the first ``Pd <= P`` pairs (``None``: no such term; ``M`` is
    treated as a constant). Returns ``(..., P)``. Memory is bounded by :data:`BLOCK_BYTES` per
    block of rows plus ``O(P (n + m) k)`` for the Jacobians.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> U, V = torch.randn(1, 3, 2, generator=g, dtype=torch.float64), torch.randn(1, 4, 2, generator=g, dtype=torch.float64)
        >>> s, ba, bb = torch.randn(1, 4, generator=g, dtype=torch.float64), torch.randn(1, 3, generator=g, dtype=torch.float64), torch.randn(1, 4, generator=g, dtype=torch.float64)
        >>> M = torch.randn(1, 3, 4, generator=g, dtype=torch.float64)
        >>> direct = ((ba[0, :, None] * bb[0] - M[0]) * torch.exp(U[0] @ V[0].T + s[0])).sum()
        >>> bool(torch.allclose(exp_bilinear_sum(U, V, s, ba, bb, M), direct))
        True
    """
    lead = torch.broadcast_shapes(
        U.shape[:-3], V.shape[:-3], s.shape[:-2], beta_a.shape[:-2], beta_b.shape[:-2]
    )
    P, n, k = U.shape[-3:]
    m = V.shape[-2]
    if M is not None and M.requires_grad:
        raise ValueError("M: exp_bilinear_sum treats M as a constant; pass M.detach()")
    U2 = U.expand(*lead, P, n, k).reshape(-1, P, n, k)
    V2 = V.expand(*lead, P, m, k).reshape(-1, P, m, k)
    s2 = s.expand(*lead, P, m).reshape(-1, P, m)
    ba2 = beta_a.expand(*lead, P, n).reshape(-1, P, n)
    bb2 = beta_b.expand(*lead, P, m).reshape(-1, P, m)
    M2 = M
    if M is not None and M.dim() > 3:
        M2 = M.expand(*lead, *M.shape[-3:]).reshape(-1, *M.shape[-3:])
    return _ExpBilinearSum.apply(U2, V2, s2, ba2, bb2, M2).reshape(*lead, P)


class _SPDInverseLogdet(torch.autograd.Function):
    """``(A⁻¹, log|A|)`` of symmetric positive-definite ``A: (..., E, E)`` from one Cholesky factor.

    Backward: ``∂L/∂A = -A⁻¹ Ḡ A⁻¹ + g A⁻¹`` with ``Ḡ`` the symmetrised gradient of the inverse and
    ``g`` that of the log-determinant (one node instead of the chain of a Cholesky, solves and
    a log-diagonal sum: at ``E <= 10`` these small matrices cost per-operation overhead only).
    """

    @staticmethod
    def forward(ctx, A: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        chol = torch.linalg.cholesky(A)
        inv = torch.cholesky_inverse(chol)
        logdet = 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        ctx.save_for_backward(inv)
        return inv, logdet

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_inv: Tensor, grad_logdet: Tensor) -> Tensor:  # type: ignore[override]
        (inv,) = ctx.saved_tensors
        grad = grad_logdet[..., None, None] * inv
        if grad_inv is not None:
            sym = 0.5 * (grad_inv + grad_inv.transpose(-1, -2))
            grad = grad - inv @ sym @ inv
        return grad


def spd_inverse_logdet(A: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse ``(..., E, E)`` and log-determinant ``(...)`` of SPD ``A: (..., E, E)``.

    From one Cholesky factor ``A = L Lᵀ``: ``A⁻¹ = L⁻ᵀ L⁻¹`` and ``log|A| = 2 Σ log L_ii``. The
    gradient is taken with respect to a symmetric ``A`` (the symmetrised gradient).

    Example:
        >>> import math, torch
        >>> inv, logdet = spd_inverse_logdet(torch.diag(torch.tensor([2.0, 4.0], dtype=torch.float64)))
        >>> [round(v, 12) for v in inv.diagonal().tolist()], abs(logdet.item() - math.log(8.0)) < 1e-15
        ([0.5, 0.25], True)
    """
    return _SPDInverseLogdet.apply(A)


@dataclass(frozen=True)
class SETerms:
    """What the moment matching needs from an SE-ARD GP posterior mean (built once, reused).

    Attributes:
        inputs: ``(..., n, E)`` training inputs (or RBF centres).
        inv_lengthscales: ``(..., D, E)`` ``1 / ℓ``.
        log_signal_variance: ``(..., D)`` ``log σ²_f``.
        beta: ``(..., D, n)`` ``(K + σ²_n I)⁻¹ y``.
        inv_k: ``(D, n, n)`` ``(K_a + σ²_n I)⁻¹`` (a constant) when the expected posterior
            variance ``E_x[var f(x)] = σ²_a - tr((K_a + σ²_n I)⁻¹ Q_aa)`` is part of the output
            covariance (a GP dynamics model), ``None`` for a deterministic GP mean (PILCO's RBF
            policy).

    The per-pair constants that do not depend on the input distribution are derived once, on
    first use, in :attr:`pairs`.

    Example:
        >>> import math, torch
        >>> f64 = dict(dtype=torch.float64)
        >>> terms = SETerms(  # a GP mean through one centre at 0 with weight 2, ℓ = 1, σ² = 1
        ...     inputs=torch.zeros(1, 1, **f64), inv_lengthscales=torch.ones(1, 1, **f64),
        ...     log_signal_variance=torch.zeros(1, **f64), beta=torch.full((1, 1), 2.0, **f64),
        ...     inv_k=None)
        >>> mean_f, cov_f, cross = se_moment_match(torch.ones(1, **f64), torch.zeros(1, 1, **f64), terms)
        >>> abs(mean_f.item() - 2 * math.exp(-0.5)) < 1e-15, abs(cov_f.item()) < 1e-15  # a point input
        (True, True)
    """

    inputs: Tensor
    inv_lengthscales: Tensor
    log_signal_variance: Tensor
    beta: Tensor
    inv_k: Tensor | None

    @functools.cached_property
    def pairs(self) -> _PairConstants:
        """The input-independent constants of the output pairs ``a <= b`` (built once)."""
        return _PairConstants.build(self)


@dataclass(frozen=True)
class _PairConstants:
    """Input-independent quantities of the pairs ``a <= b`` (shapes with ``P = D(D+1)/2``)."""

    scale_b: Tensor  # (..., D, E, E) Λ_a^{-½} ⊗ Λ_a^{-½} entries, for B_a = Λ^{-½} S Λ^{-½} + I
    lam_a: Tensor  # (..., P, E) Λ_a⁻¹ diagonal
    lam_b: Tensor  # (..., P, E) Λ_b⁻¹ diagonal
    scale_r: Tensor  # (..., P, E, E) p_i p_j with p = (Λ_a⁻¹ + Λ_b⁻¹)^{½}
    inv_scale_r: Tensor  # (..., P, E, E) 1 / (p_i p_j)
    log_sf2_a: Tensor  # (..., P, 1)
    log_sf2_b: Tensor  # (..., P, 1)
    sf2_diag: Tensor  # (..., P) σ²_a on diagonal pairs (latent variance), else 0
    beta_a: Tensor  # (..., P, n)
    beta_b: Tensor  # (..., P, n)
    centre: Tensor  # (..., 1, E) reference point x_ref of the inputs
    v_const: Tensor  # (..., P, n, E + 1) [Λ_b⁻¹ (x_j - x_ref), 1]
    to_matrix: Tensor  # (D, D) pair index of each output pair

    @staticmethod
    def build(terms: SETerms) -> _PairConstants:
        inv_ell = terms.inv_lengthscales
        D = inv_ell.shape[-2]
        ia, ib = pair_indices(D, inv_ell.device)
        inv_lam = inv_ell.square()
        lam_a, lam_b = inv_lam[..., ia, :], inv_lam[..., ib, :]
        p_diag = (lam_a + lam_b).sqrt()
        scale_r = p_diag[..., :, None] * p_diag[..., None, :]
        log_sf2 = terms.log_signal_variance
        diag = _diagonal_pair_mask(D, inv_ell.device)
        latent = terms.inv_k is not None
        sf2_diag = torch.where(diag, log_sf2[..., ia].exp(), 0.0) if latent else None
        centre = terms.inputs.mean(-2, keepdim=True).detach()
        shifted = (terms.inputs - centre)[..., None, :, :] * lam_b[..., :, None, :]
        return _PairConstants(
            scale_b=inv_ell[..., :, :, None] * inv_ell[..., :, None, :],
            lam_a=lam_a,
            lam_b=lam_b,
            scale_r=scale_r,
            inv_scale_r=1.0 / scale_r,
            log_sf2_a=log_sf2[..., ia, None],
            log_sf2_b=log_sf2[..., ib, None],
            sf2_diag=torch.zeros_like(p_diag[..., 0]) if sf2_diag is None else sf2_diag,
            beta_a=terms.beta[..., ia, :],
            beta_b=terms.beta[..., ib, :],
            centre=centre,
            v_const=torch.cat([shifted, torch.ones_like(shifted[..., :1])], dim=-1),
            to_matrix=pair_to_matrix_index(D, inv_ell.device),
        )


@functools.cache
def pair_indices(num_outputs: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Indices ``(a, b)`` of the pairs ``a <= b``: two ``(P,)`` tensors, ``P = D(D+1)/2``.

    The ``D`` diagonal pairs ``(a, a)`` come first (so per-pair tensors of the diagonal pairs are
    a leading slice), then the pairs ``a < b`` in row-major order.

    Example:
        >>> [t.tolist() for t in pair_indices(3)]
        [[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]
    """
    diag = torch.arange(num_outputs, device=device)
    upper = torch.triu_indices(num_outputs, num_outputs, offset=1, device=device)
    return torch.cat([diag, upper[0]]), torch.cat([diag, upper[1]])


@functools.cache
def _diagonal_pair_mask(num_outputs: int, device: torch.device | None = None) -> Tensor:
    ia, ib = pair_indices(num_outputs, device)
    return ia == ib


@functools.cache
def pair_to_matrix_index(num_outputs: int, device: torch.device | None = None) -> Tensor:
    """``(D, D)`` index into the pair vector: entry ``[a, b]`` is the pair of ``(min, max)``
    (symmetric; the inverse of :func:`pair_indices`).

    Example:
        >>> pair_to_matrix_index(3).tolist()
        [[0, 3, 4], [3, 1, 5], [4, 5, 2]]
    """
    ia, ib = pair_indices(num_outputs, device)
    lookup = torch.empty(num_outputs, num_outputs, dtype=torch.long, device=device)
    pairs = torch.arange(ia.numel(), device=device)
    lookup[ia, ib] = pairs
    lookup[ib, ia] = pairs
    return lookup


def se_moment_match(mean: Tensor, cov: Tensor, terms: SETerms) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of ``f(x̃)``, ``x̃ ~ N(mean, cov)``: mean ``(..., D)``, covariance
    ``(..., D, D)`` and ``Cov[x̃, f(x̃)] = S C: (..., E, D)``; see
    :func:`se_moment_match_factor` for the formulas (unchecked inputs).

    Example:
        >>> import torch
        >>> from safe_pilco.models import MGPR
        >>> X = torch.linspace(-1, 1, 5, dtype=torch.float64)[:, None]
        >>> gp = MGPR(X, torch.sin(X), lengthscales=[0.8], signal_variance=1.0, noise_variance=0.01)
        >>> m = torch.tensor([0.3], dtype=torch.float64)
        >>> mean_f, cov_f, cross = se_moment_match(m, torch.zeros(1, 1, dtype=torch.float64), gp.posterior_terms())
        >>> mu, var = gp.predict(m)  # a point input: the GP's prediction at m
        >>> bool(torch.allclose(mean_f, mu)), bool(torch.allclose(cov_f[0], var)), cross.abs().max().item()
        (True, True, 0.0)
    """
    mean_f, cov_f, factor = se_moment_match_factor(mean, cov, terms)
    return mean_f, cov_f, torch.matmul(cov, factor)


def se_moment_match_factor(
    mean: Tensor, cov: Tensor, terms: SETerms
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of ``f(x̃)``, ``x̃ ~ N(mean, cov)``, for an SE-ARD GP posterior mean.

    Inputs are not validated here (see ``MGPR.moment_match`` for the checked entry point).

    Args:
        mean: ``(..., E)`` input mean ``m``.
        cov: ``(..., E, E)`` input covariance ``S`` (positive semi-definite; may be singular).
        terms: the posterior's :class:`SETerms`.

    Returns:
        mean_f: ``(..., D)`` ``E[f(x̃)]``.
        cov_f: ``(..., D, D)`` ``Cov[f(x̃)]`` (latent ``f``, no observation noise).
        factor: ``(..., E, D)`` the matrix ``C`` with ``Cov[x̃, f(x̃)] = S C`` (here
            ``C_a = (S + Λ_a)⁻¹ Σ_i β_ai q_ai ν_i``, computed without inverting ``S``). For any
            ``y`` jointly Gaussian with ``x̃``, ``Cov[y, x̃] C`` is the matching linear-Gaussian
            ``Cov[y, f(x̃)]`` (exact where ``y`` is part of ``x̃``), which PILCO needs when the
            GP sees features of the state rather than the state itself.

    Steps:
        1. ``ν = X - m`` and the scaled ``ν̃_a = ν Λ_a^{-½}``; Cholesky of ``B_a``; ``q_a``, ``μ_a``
           and ``Cov[x̃, f_a]`` by triangular solves.
        2. For each pair ``a <= b``: Cholesky of ``R̃``, ``T = R⁻¹S``, the factors of the exponent
           ``r_i + s_j + a_iᵀ T b_j`` and ``y_ab = β_aᵀ Q_ab β_b - δ_ab tr(K_a⁻¹ Q_aa)`` by
           :func:`exp_bilinear_sum`. With ``w = Λ_b⁻¹ (m - x_ref)``, ``b_j = Λ_b⁻¹(x_j - x_ref) - w``
           splits into a constant and a shift that is folded into ``r_i``, so the ``(n, n)`` pass
           only needs the gradient of ``U`` and of ``s`` (column sums), not of ``V``.
        3. ``Cov[f_a, f_b] = y_ab (+ σ²_a if a = b and latent) - μ_a μ_b``, mirrored to ``(D, D)``.

    ``factor`` is pilco-matlab's ``V`` (``gp0`` returns ``inv(s) * Cov[x̃, f]``) where ``S`` is
    invertible, and is defined without that inverse.

    Example:
        >>> import torch
        >>> from safe_pilco.models import MGPR
        >>> X = torch.linspace(-1, 1, 5, dtype=torch.float64)[:, None].expand(5, 2) * torch.tensor([1.0, -0.5], dtype=torch.float64)
        >>> gp = MGPR(X, torch.sin(X), lengthscales=[0.8, 1.2], signal_variance=1.0, noise_variance=0.01)
        >>> m, S = torch.tensor([0.2, 0.1], dtype=torch.float64), torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=torch.float64)
        >>> mean_f, cov_f, C = se_moment_match_factor(m, S, gp.posterior_terms())
        >>> _, _, cross = se_moment_match(m, S, gp.posterior_terms())
        >>> bool(torch.allclose(S @ C, cross)), bool(torch.allclose(cov_f, cov_f.T))
        (True, True)
    """
    fused_out = _fused_se_moments(mean, cov, terms)  # by the setting (safe_pilco.settings)
    if fused_out is not None:
        return fused_out
    X = terms.inputs
    inv_ell = terms.inv_lengthscales
    c = terms.pairs
    E = inv_ell.shape[-1]
    eye = torch.eye(E, dtype=cov.dtype, device=cov.device)

    # Step 1: mean and input-output covariance.
    nu = X - mean[..., None, :]  # (..., n, E)
    nu_scaled = nu[..., None, :, :] * inv_ell[..., :, None, :]  # (..., D, n, E)
    inv_b, log_det_b = spd_inverse_logdet(cov[..., None, :, :] * c.scale_b + eye)  # (..., D, E, E)
    t_b = torch.matmul(nu_scaled, inv_b)  # (..., D, n, E) = ν̃ B⁻¹
    q = torch.exp(
        (terms.log_signal_variance - 0.5 * log_det_b)[..., None] - 0.5 * (t_b * nu_scaled).sum(-1)
    )
    beta_q = terms.beta * q  # (..., D, n)
    mean_f = beta_q.sum(-1)
    v = torch.matmul(beta_q[..., None, :], t_b)  # (..., D, 1, E) = (β∘q)ᵀ ν̃ B⁻¹
    factor = (v.squeeze(-2) * inv_ell).transpose(-1, -2)  # (..., E, D)

    # Step 2: second moments for the pairs a <= b.
    inv_r, log_det_r = spd_inverse_logdet(cov[..., None, :, :] * c.scale_r + eye)  # (..., P, E, E)
    T = (eye - inv_r) * c.inv_scale_r  # (..., P, E, E) = R⁻¹S
    nu_sq = nu.square()  # (..., n, E)
    a_vec = nu[..., None, :, :] * c.lam_a[..., :, None, :]  # (..., P, n, E)
    b_vec = nu[..., None, :, :] * c.lam_b[..., :, None, :]
    a_t = torch.matmul(a_vec, T)
    shift = (mean[..., None, :] - c.centre) * c.lam_b  # (..., P, E) = w
    r = (
        c.log_sf2_a
        - 0.5 * torch.matmul(c.lam_a, nu_sq.transpose(-1, -2))
        + ((0.5 * a_vec - shift[..., None, :]) * a_t).sum(-1)
        - 0.5 * log_det_r[..., None]
    )  # (..., P, n): log k_a(x_i, m) + ½ a_iᵀ T a_i - ½ log|R| - a_iᵀ T w
    s = (
        c.log_sf2_b
        - 0.5 * torch.matmul(c.lam_b, nu_sq.transpose(-1, -2))
        + 0.5 * (torch.matmul(b_vec, T) * b_vec).sum(-1)
    )  # (..., P, n): log k_b(x_j, m) + ½ b_jᵀ T b_j
    U = torch.cat([a_t, r[..., None]], dim=-1)
    second = exp_bilinear_sum(U, c.v_const, s, c.beta_a, c.beta_b, terms.inv_k)  # (..., P)

    # Step 3: covariance.
    cov_pairs = second + c.sf2_diag
    cov_f = cov_pairs[..., c.to_matrix] - mean_f[..., :, None] * mean_f[..., None, :]
    return mean_f, cov_f, factor


class _SEMoments(torch.autograd.Function):
    """:func:`se_moment_match_factor` as one node: the fused C++ forward and its hand-derived
    backward (``_se_moments.cpp``). Inputs flattened: ``mean: (L, E)``, ``cov: (L, E, E)``,
    ``X: (Lt, n, E)``, ``inv_ell: (Lt, D, E)``, ``log_sf2: (Lt, D)``, ``beta: (Lt, D, n)`` with
    ``Lt in {1, L}``, ``inv_k: (D, n, n)`` constant or ``None``.

    Backward, in the notation of :func:`se_moment_match_factor` (``ν̃_ai = ν_i ∘ ℓ_a⁻¹``,
    ``t_ai = B_a⁻¹ ν̃_ai``, ``a_i = Λ_a⁻¹ ν_i``, ``b_j = Λ_b⁻¹ ν_j``, ``w = Λ_b⁻¹ (m - x_ref)``,
    ``U_i = [T a_i, ρ_i]``, ``V_j = [Λ_b⁻¹ (x_j - x_ref), 1]``, ``s_j``, ``G = (β_a β_bᵀ - M) ∘ Q``):

    * ``ḡ_y = Ḡ_ab + Ḡ_ba`` (``Ḡ_aa`` on the diagonal), ``μ̄_a += -Σ_b (Ḡ_ab + Ḡ_ba) μ_b``;
    * from the ``(n, n)`` pass: ``Ū_i = ḡ_y (G V)_i``, ``s̄_j = ḡ_y (Gᵀ1)_j``,
      ``V̄_j = ḡ_y (Gᵀ U)_j``, ``β̄_a = ḡ_y Q β_b``, ``β̄_b = ḡ_y Qᵀ β_a``;
    * ``ρ_i = log σ²_a - ½ ν_iᵀΛ_a⁻¹ν_i + (½ a_i - w)ᵀ T a_i - ½ log|R|`` and
      ``s_j = log σ²_b - ½ ν_jᵀΛ_b⁻¹ν_j + ½ b_jᵀ T b_j`` give ``ā_i, b̄_j, w̄, T̄`` and the
      lengthscale and ``ν`` terms; ``T = P⁻¹ (I - R̃⁻¹) P⁻¹`` and ``R̃ = P S P + I`` give ``S̄`` and
      ``P̄`` (through ``Ā = -A⁻¹ sym(Ā⁻¹) A⁻¹ + (log|A|)‾ A⁻¹``);
    * step 1: ``v̄_a = F̄_a ∘ ℓ_a⁻¹``, ``(βq)‾_ai = μ̄_a + v̄_a · t_ai``, ``(log q)‾ = (βq)‾ β q``,
      ``t̄_ai = β_ai q_ai v̄_a``, then ``ν̃̄ = B⁻¹ t̄ - (log q)‾ t``,
      ``(B⁻¹)‾ = Σ_i t̄ ν̃ᵀ - ½ (log q)‾ ν̃ ν̃ᵀ``, ``(log|B|)‾ = -½ Σ (log q)‾``;
    * ``ν = X - m``: ``X̄ += ν̄``, ``m̄ -= Σ_i ν̄_i``.

    Tested against autograd through the composed torch path (values and gradients, float64) and
    by ``gradcheck`` (``tests/moments/test_se.py``).
    """

    @staticmethod
    def forward(ctx, mean, cov, X, inv_ell, log_sf2, beta, inv_k):  # type: ignore[override]
        need = ctx.needs_input_grad
        need_grad = any(need[:6])
        need_terms = any(need[2:6])
        out = _fused.call_op(
            "se_moments_forward",
            mean,
            cov,
            X,
            inv_ell,
            log_sf2,
            beta,
            mean.new_empty(0) if inv_k is None else inv_k,
            need_grad,
            need_terms,
        )
        mean_f, cov_f, factor = out[:3]
        if need_grad:
            ctx.save_for_backward(mean, cov, X, inv_ell, log_sf2, beta, mean_f, *out[3:])
        ctx.latent = inv_k is not None
        ctx.need_terms = need_terms
        return mean_f, cov_f, factor

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_mean_f, g_cov_f, g_factor):  # type: ignore[override]
        saved = ctx.saved_tensors
        mean = saved[0]
        L, E = mean.shape
        D = saved[3].shape[-2]
        zero = mean.new_zeros(())
        grads = _fused.call_op(
            "se_moments_backward",
            *saved[:6],
            ctx.latent,
            *saved[6:],
            zero.expand(L, D) if g_mean_f is None else g_mean_f,
            zero.expand(L, D, D) if g_cov_f is None else g_cov_f,
            zero.expand(L, E, D) if g_factor is None else g_factor,
            ctx.need_terms,
        )
        need = ctx.needs_input_grad
        return (*(g if need[i] else None for i, g in enumerate(grads)), None)


def flatten_batch(
    mean: Tensor, cov: Tensor, terms: SETerms
) -> tuple[tuple[int, ...], list[Tensor]]:
    """Inputs and GP terms with their batch dims broadcast and flattened to one, for the fused
    operations: the batch shape ``lead`` and, contiguous, ``mean: (L, E)``, ``cov: (L, E, E)``,
    ``inputs: (Lt, n, E')``, ``inv_lengthscales: (Lt, D, E')``, ``log_signal_variance: (Lt, D)``,
    ``beta: (Lt, D, n)`` with ``L = prod(lead)`` and ``Lt = 1`` (one GP shared by all inputs) or
    ``L`` (one per input: a batch of controllers). The GP's input dim ``E'`` is ``E`` in moment
    matching; the fused rollout passes the state with a controller that reads features of it.
    ``terms.inv_k`` is not touched.

    Example:
        >>> import torch
        >>> from safe_pilco.models import MGPR
        >>> gp = MGPR(torch.zeros(4, 2, dtype=torch.float64), torch.zeros(4, 1, dtype=torch.float64))
        >>> lead, (mean, cov, X, *_) = flatten_batch(torch.zeros(2, 3, 2, dtype=torch.float64), torch.zeros(2, 3, 2, 2, dtype=torch.float64), gp.posterior_terms())
        >>> lead, tuple(mean.shape), tuple(cov.shape), tuple(X.shape)  # L = 6, one shared GP
        ((2, 3), (6, 2), (6, 2, 2), (1, 4, 2))
    """
    X, inv_ell, log_sf2, beta = (
        terms.inputs,
        terms.inv_lengthscales,
        terms.log_signal_variance,
        terms.beta,
    )
    E, Et, D, n = mean.shape[-1], X.shape[-1], inv_ell.shape[-2], X.shape[-2]
    term_lead = torch.broadcast_shapes(
        X.shape[:-2], inv_ell.shape[:-2], log_sf2.shape[:-1], beta.shape[:-2]
    )
    lead = torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2], term_lead)
    L = math.prod(lead)
    if math.prod(term_lead) == 1:
        gp = (
            X.reshape(1, n, Et),
            inv_ell.reshape(1, D, Et),
            log_sf2.reshape(1, D),
            beta.reshape(1, D, n),
        )
    else:
        gp = (
            X.expand(*lead, n, Et).reshape(L, n, Et),
            inv_ell.expand(*lead, D, Et).reshape(L, D, Et),
            log_sf2.expand(*lead, D).reshape(L, D),
            beta.expand(*lead, D, n).reshape(L, D, n),
        )
    state = (mean.expand(*lead, E).reshape(L, E), cov.expand(*lead, E, E).reshape(L, E, E))
    return tuple(lead), [t if t.is_contiguous() else t.contiguous() for t in (*state, *gp)]


def _fused_se_moments(
    mean: Tensor, cov: Tensor, terms: SETerms
) -> tuple[Tensor, Tensor, Tensor] | None:
    """:func:`se_moment_match_factor` by :class:`_SEMoments`, or ``None`` where it does not apply
    (not CPU float32/float64, a differentiable or batched ``inv_k``) or the kernel setting says
    not to (:func:`safe_pilco.settings.use_fused`: ``"torch"``, or ``"auto"`` without a kernel;
    ``"fused"`` without one raises :class:`~safe_pilco.errors.KernelUnavailable`)."""
    X, inv_ell, log_sf2, beta, inv_k = (
        terms.inputs,
        terms.inv_lengthscales,
        terms.log_signal_variance,
        terms.beta,
        terms.inv_k,
    )
    if not _fused.supports(mean, cov, X, inv_ell, log_sf2, beta, inv_k):
        return None
    if inv_k is not None and (inv_k.requires_grad or inv_k.dim() != 3):
        return None
    if not _settings.use_fused():
        return None
    lead, args = flatten_batch(mean, cov, terms)
    E, D = mean.shape[-1], inv_ell.shape[-2]
    mean_f, cov_f, factor = _SEMoments.apply(*args, inv_k if inv_k is None else inv_k.detach())
    return (
        mean_f.reshape(*lead, D),
        cov_f.reshape(*lead, D, D),
        factor.reshape(*lead, E, D),
    )


def se_ard_kernel(
    x1: Tensor, x2: Tensor, inv_lengthscales: Tensor, log_signal_variance: Tensor
) -> Tensor:
    """SE-ARD kernel matrices for D outputs.

    ``k_a(x, x') = σ²_a exp(-½ Σ_e ((x_e - x'_e) / ℓ_ae)²)``.

    Shapes (leading dims broadcast): ``x1: (..., n, E)``, ``x2: (..., m, E)``,
    ``inv_lengthscales: (..., D, E)`` (``1/ℓ``), ``log_signal_variance: (..., D)``;
    returns ``(..., D, n, m)``.

    Example:
        >>> import math, torch
        >>> x = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
        >>> K = se_ard_kernel(x, x, torch.tensor([[2.0]], dtype=torch.float64), torch.tensor([math.log(3.0)], dtype=torch.float64))
        >>> tuple(K.shape), [round(v, 12) for v in K[0].diagonal().tolist()]  # (D, n, m); k(x, x) = σ²
        ((1, 2, 2), [3.0, 3.0])
        >>> abs(K[0, 0, 1].item() - 3 * math.exp(-0.5 * 2.0**2)) < 1e-15  # distance 1, ℓ = ½
        True
    """
    centre = x2.mean(-2, keepdim=True).detach()  # translation invariance: expand near the data
    a = (x1 - centre)[..., None, :, :] * inv_lengthscales[..., :, None, :]  # (..., D, n, E)
    b = (x2 - centre)[..., None, :, :] * inv_lengthscales[..., :, None, :]  # (..., D, m, E)
    sq = (
        a.square().sum(-1)[..., :, None]
        + b.square().sum(-1)[..., None, :]
        - 2.0 * torch.matmul(a, b.transpose(-1, -2))
    ).clamp_min(0.0)
    return torch.exp(log_signal_variance[..., :, None, None] - 0.5 * sq)
