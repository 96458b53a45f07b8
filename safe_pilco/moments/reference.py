"""The plain textbook moment matching: PILCO's ``gp0``, ``gSin`` and ``gTrig`` written from the
published formulas with explicit loops, inverses and determinants.

These are the oracles the fast paths (:mod:`safe_pilco.moments.se`, :mod:`.squash`,
:mod:`.trig` and the compiled kernel) are tested against: slow (``O(D² n² E³)`` for ``gp0``),
unbatched, float64, and written for reading, not for use. Notation follows Deisenroth (2010),
*Efficient Reinforcement Learning using Gaussian Processes*, §2.3 and App. A.

Example:
    >>> import torch
    >>> m, S = torch.tensor([0.3], dtype=torch.float64), torch.tensor([[0.2]], dtype=torch.float64)
    >>> mean, cov, cross = gsin(m, S, torch.tensor([2.0], dtype=torch.float64))
    >>> round(float(mean[0]), 6)  # 2 exp(-0.1) sin 0.3
    0.534795
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["gp0", "gsin", "gtrig"]


def gp0(
    X: Tensor,
    Y: Tensor,
    ell: Tensor,
    sf2: Tensor,
    sn2: Tensor,
    m: Tensor,
    S: Tensor,
    *,
    latent: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """GP prediction at an uncertain input: the exact mean and covariance of ``f(x)``,
    ``x ~ N(m, S)``, for ``D`` independent SE-kernel GPs (PILCO's ``gp0``).

    Inputs:
        X: ``(n, E)`` training inputs; Y: ``(n, D)`` training targets.
        ell: ``(D, E)`` length-scales; sf2: ``(D,)`` signal variances; sn2: ``(D,)`` noise
        variances.
        m: ``(E,)`` input mean; S: ``(E, E)`` input covariance.
        latent: include the expected posterior variance ``E_x[var f_a(x)]`` on the diagonal
        (the dynamics model); ``False`` gives the RBF-policy variant (mean function only).

    Outputs:
        mean ``(D,)``, cov ``(D, D)`` and the cross-covariance ``Cov[x, f]: (E, D)``.

    Steps:
        1. ``β_a = (K_a + σ²_{n,a} I)⁻¹ y_a`` for each output ``a``.
        2. ``q_ai = σ²_{f,a} |S Λ_a⁻¹ + I|^{-½} exp(-½ ν_iᵀ (S + Λ_a)⁻¹ ν_i)``, ``ν_i = x_i - m``;
           ``mean_a = β_aᵀ q_a`` and ``Cov[x, f_a] = S (S + Λ_a)⁻¹ Σ_i β_ai q_ai ν_i``.
        3. ``Q_ab,ij = k_a(x_i, m) k_b(x_j, m) |R|^{-½} exp(½ zᵀ R⁻¹ S z)`` with
           ``R = S (Λ_a⁻¹ + Λ_b⁻¹) + I`` and ``z = Λ_a⁻¹ ν_i + Λ_b⁻¹ ν_j``;
           ``E[f_a f_b] = β_aᵀ Q_ab β_b`` (plus ``σ²_{f,a} - tr((K_a + σ²_{n,a} I)⁻¹ Q_aa)`` on
           the diagonal when ``latent``); ``cov = E[f fᵀ] - mean meanᵀ``.

    Example:
        >>> import math, torch
        >>> t = lambda v: torch.tensor(v, dtype=torch.float64)
        >>> X, Y = t([[0.0]]), t([[1.0]])  # one training point, ℓ = 1, σ²_f = 1, σ²_n = 0.01
        >>> mean, cov, cross = gp0(X, Y, t([[1.0]]), t([1.0]), t([0.01]), t([1.0]), t([[0.5]]))
        >>> abs(mean.item() - math.exp(-0.5 / 1.5) / math.sqrt(1.5) / 1.01) < 1e-15
        True
    """
    n, E = X.shape
    D = Y.shape[1]
    eye_e = torch.eye(E, dtype=X.dtype)
    eye_n = torch.eye(n, dtype=X.dtype)

    def k(a: int, x1: Tensor, x2: Tensor) -> Tensor:
        d = (x1 - x2) / ell[a]
        return sf2[a] * torch.exp(-0.5 * (d * d).sum())

    Kinv, beta = [], []
    for a in range(D):
        K = torch.stack([torch.stack([k(a, X[i], X[j]) for j in range(n)]) for i in range(n)])
        Ki = torch.linalg.inv(K + sn2[a] * eye_n)
        Kinv.append(Ki)
        beta.append(Ki @ Y[:, a])
    nu = X - m
    mean = torch.zeros(D, dtype=X.dtype)
    cross = torch.zeros(E, D, dtype=X.dtype)
    for a in range(D):
        lam = torch.diag(ell[a] ** 2)
        inv_sl = torch.linalg.inv(S + lam)
        det = torch.linalg.det(S @ torch.linalg.inv(lam) + eye_e)
        acc = torch.zeros(E, dtype=X.dtype)
        for i in range(n):
            q = sf2[a] * det**-0.5 * torch.exp(-0.5 * nu[i] @ inv_sl @ nu[i])
            mean[a] = mean[a] + beta[a][i] * q
            acc = acc + beta[a][i] * q * nu[i]
        cross[:, a] = S @ inv_sl @ acc
    second = torch.zeros(D, D, dtype=X.dtype)
    for a in range(D):
        for b in range(D):
            ia = torch.diag(ell[a] ** -2)
            ib = torch.diag(ell[b] ** -2)
            R = S @ (ia + ib) + eye_e
            Rinv = torch.linalg.inv(R)
            detR = torch.linalg.det(R)
            Q = torch.zeros(n, n, dtype=X.dtype)
            for i in range(n):
                for j in range(n):
                    z = ia @ nu[i] + ib @ nu[j]
                    Q[i, j] = (
                        k(a, X[i], m)
                        * k(b, X[j], m)
                        * detR**-0.5
                        * torch.exp(0.5 * z @ Rinv @ S @ z)
                    )
            second[a, b] = beta[a] @ Q @ beta[b]
            if a == b and latent:
                second[a, b] = second[a, b] + sf2[a] - torch.trace(Kinv[a] @ Q)
    cov = second - mean[:, None] * mean[None, :]
    return mean, cov, cross


def _expected_cos_sin(w: Tensor, m: Tensor, S: Tensor) -> tuple[Tensor, Tensor]:
    """``E[cos(wᵀx)]`` and ``E[sin(wᵀx)]`` for ``x ~ N(m, S)``: ``exp(-½ wᵀSw) (cos, sin)(wᵀm)``."""
    damp = torch.exp(-0.5 * w @ S @ w)
    return damp * torch.cos(w @ m), damp * torch.sin(w @ m)


def gsin(m: Tensor, S: Tensor, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the sine-squashed action ``g(u) = e ∘ sin(u)``, ``u ~ N(m, S)`` (``gSin``).

    Inputs: m ``(F,)``, S ``(F, F)``, amplitudes e ``(F,)``.
    Outputs: mean ``(F,)``, cov ``(F, F)`` and ``Cov[u, g(u)]: (F, F)``.

    Steps: ``E[sin u_a] = exp(-S_aa/2) sin m_a``;
    ``E[sin u_a sin u_b] = ½ (E[cos(u_a - u_b)] - E[cos(u_a + u_b)])``;
    ``Cov[u, sin u_a] = S_{:,a} exp(-S_aa/2) cos m_a`` (Stein's lemma).

    Example:
        >>> import math, torch
        >>> t = lambda v: torch.tensor(v, dtype=torch.float64)
        >>> mean, cov, cross = gsin(t([0.0]), t([[0.5]]), t([1.0]))
        >>> mean.item(), abs(cov.item() - (1 - math.exp(-1.0)) / 2) < 1e-15  # sin is odd
        (0.0, True)
    """
    F = m.shape[0]
    unit = torch.eye(F, dtype=m.dtype)
    mean = torch.zeros(F, dtype=m.dtype)
    cross = torch.zeros(F, F, dtype=m.dtype)
    for a in range(F):
        c, s = _expected_cos_sin(unit[a], m, S)
        mean[a] = e[a] * s
        cross[:, a] = S[:, a] * e[a] * c
    cov = torch.zeros(F, F, dtype=m.dtype)
    for a in range(F):
        for b in range(F):
            c_minus, _ = _expected_cos_sin(unit[a] - unit[b], m, S)
            c_plus, _ = _expected_cos_sin(unit[a] + unit[b], m, S)
            cov[a, b] = e[a] * e[b] * 0.5 * (c_minus - c_plus) - mean[a] * mean[b]
    return mean, cov, cross


def gtrig(m: Tensor, S: Tensor, angle_dims: Sequence[int]) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``φ = [x, sin θ, cos θ]``, ``θ = x[angle_dims]``, for ``x ~ N(m, S)``
    (``gTrig`` with the state kept in front, the ordering of :mod:`safe_pilco.moments.trig`).

    Inputs: m ``(D,)``, S ``(D, D)``, the ``K`` angle indices.
    Outputs: mean ``(D + 2K,)``, cov ``(D + 2K, D + 2K)`` and ``Cov[x, φ]: (D, D + 2K)``.

    Steps: each feature is ``x_d``, ``sin(wᵀx)`` or ``cos(wᵀx)`` with ``w`` a unit vector;
    products of two trigonometric features are sums of ``cos``/``sin`` of ``(w₁ ± w₂)ᵀx``,
    whose expectations are ``exp(-½ wᵀSw) (cos, sin)(wᵀm)``; a state coordinate times a
    trigonometric feature follows from Stein's lemma, ``E[x g(x)] = m E[g] + S E[∇g]``.

    Example:
        >>> import math, torch
        >>> t = lambda v: torch.tensor(v, dtype=torch.float64)
        >>> mean, cov, cross = gtrig(t([1.0]), t([[0.4]]), [0])  # φ = [θ, sin θ, cos θ]
        >>> damp = math.exp(-0.2)
        >>> bool(torch.allclose(mean, t([1.0, damp * math.sin(1.0), damp * math.cos(1.0)])))
        True
    """
    D = m.shape[0]
    unit = torch.eye(D, dtype=m.dtype)
    # feature i: ("x", d) | ("sin", d) | ("cos", d)
    feats = [("x", d) for d in range(D)]
    feats += [("sin", d) for d in angle_dims] + [("cos", d) for d in angle_dims]

    def expect(kind: str, w: Tensor) -> Tensor:
        c, s = _expected_cos_sin(w, m, S)
        return s if kind == "sin" else c

    def expect_grad(kind: str, d: int) -> Tensor:
        """``E[∇ g(x)]`` for ``g = sin x_d`` or ``cos x_d``."""
        c, s = _expected_cos_sin(unit[d], m, S)
        return unit[d] * (c if kind == "sin" else -s)

    P = len(feats)
    mean = torch.zeros(P, dtype=m.dtype)
    for i, (kind, d) in enumerate(feats):
        mean[i] = m[d] if kind == "x" else expect(kind, unit[d])
    second = torch.zeros(P, P, dtype=m.dtype)
    for i, (ki, di) in enumerate(feats):
        for j, (kj, dj) in enumerate(feats):
            if ki == "x" and kj == "x":
                second[i, j] = S[di, dj] + m[di] * m[dj]
            elif ki == "x" or kj == "x":
                (_, dx), (kt, dt) = ((ki, di), (kj, dj)) if ki == "x" else ((kj, dj), (ki, di))
                second[i, j] = m[dx] * expect(kt, unit[dt]) + S[dx] @ expect_grad(kt, dt)
            else:
                wp, wm = unit[di] + unit[dj], unit[di] - unit[dj]
                cp, sp = _expected_cos_sin(wp, m, S)
                cm, sm = _expected_cos_sin(wm, m, S)
                if ki == "sin" and kj == "sin":
                    second[i, j] = 0.5 * (cm - cp)
                elif ki == "cos" and kj == "cos":
                    second[i, j] = 0.5 * (cm + cp)
                elif ki == "sin":  # sin θ_i cos θ_j
                    second[i, j] = 0.5 * (sp + sm)
                else:  # cos θ_i sin θ_j
                    second[i, j] = 0.5 * (sp - sm)
    cov = second - mean[:, None] * mean[None, :]
    cross = second[:D] - m[:, None] * mean[None, :]
    return mean, cov, cross
