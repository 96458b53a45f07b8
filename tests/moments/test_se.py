"""Tests of safe_pilco.moments.se: the blocked exp-bilinear reduction and SE moment matching."""

from __future__ import annotations

import pytest
import torch

import safe_pilco.moments.se as se_mod
from safe_pilco.moments.se import (
    SETerms,
    exp_bilinear_sum,
    pair_indices,
    pair_to_matrix_index,
    se_ard_kernel,
    se_moment_match,
)

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")


def _dense_exp_bilinear(U, V, s, beta_a, beta_b, M=None):
    """``Σ_ij (β_a,i β_b,j - M_ij) exp(U_i · V_j + s_j)`` with the full (n, m) matrices."""
    expo = torch.matmul(U, V.transpose(-1, -2)) + s[..., None, :]
    H = beta_a[..., :, None] * beta_b[..., None, :]
    if M is not None:
        pd = M.shape[-3]
        H = torch.cat([H[..., :pd, :, :] - M, H[..., pd:, :, :]], dim=-3)
    return (H * expo.exp()).sum((-2, -1))


def _ebs_inputs(gen, lead=((2,), (2,), (2,), (2,), (2,)), P=3, n=5, m=6, k=4, pd=2, m_lead=None):
    """U, V, s, β_a, β_b with the given leading dims, and M for the first ``pd`` pairs."""
    lu, lv, ls, la, lb = lead
    U = 0.4 * torch.randn(*lu, P, n, k, generator=gen, dtype=DT)
    V = 0.4 * torch.randn(*lv, P, m, k, generator=gen, dtype=DT)
    s = 0.3 * torch.randn(*ls, P, m, generator=gen, dtype=DT)
    beta_a = torch.randn(*la, P, n, generator=gen, dtype=DT)
    beta_b = torch.randn(*lb, P, m, generator=gen, dtype=DT)
    M = None
    if pd:
        M = torch.randn(*(m_lead or ()), pd, n, m, generator=gen, dtype=DT)
    return U, V, s, beta_a, beta_b, M


# ------------------------------------------------------------------------ exp_bilinear_sum
@pytest.mark.parametrize(
    ("pd", "m_lead"),
    [(0, None), (2, None), (2, (2, 3)), (3, None)],
    ids=["no-M", "shared-M", "batched-M", "M-on-all-pairs"],
)
def test_exp_bilinear_sum_matches_dense_formula(pd, m_lead):
    gen = torch.Generator().manual_seed(0)
    # Leading dims broadcast: U (3,), V none, s (2, 1), β_a (3,), β_b (2, 3) -> lead (2, 3).
    lead = ((3,), (), (2, 1), (3,), (2, 3))
    U, V, s, ba, bb, M = _ebs_inputs(gen, lead=lead, pd=pd, m_lead=m_lead)
    got = exp_bilinear_sum(U, V, s, ba, bb, M)
    assert got.shape == (2, 3, 3)
    want = _dense_exp_bilinear(U, V, s, ba, bb, M)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12 * float(want.abs().max()))


@pytest.mark.parametrize(
    ("pd", "m_lead"), [(0, None), (1, None), (1, (2,))], ids=["no-M", "shared-M", "batched-M"]
)
def test_exp_bilinear_sum_gradcheck(pd, m_lead):
    """Gradients w.r.t. U, V, s, β_a and β_b (β requiring grad: the RBF policy), batched."""
    gen = torch.Generator().manual_seed(1)
    lead = ((2,), (), (2,), (), (2,))
    U, V, s, ba, bb, M = _ebs_inputs(gen, lead=lead, P=2, n=3, m=4, k=2, pd=pd, m_lead=m_lead)
    inputs = [t.requires_grad_(True) for t in (U, V, s, ba, bb)]
    assert torch.autograd.gradcheck(lambda *a: exp_bilinear_sum(*a, M), inputs)


def test_exp_bilinear_sum_gradcheck_partial_requires_grad():
    """Only some inputs require a gradient (the Jacobians are accumulated selectively)."""
    gen = torch.Generator().manual_seed(2)
    U, V, s, ba, bb, M = _ebs_inputs(gen, P=2, n=3, m=4, k=2, pd=1)
    U.requires_grad_(True)
    s.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda u, t: exp_bilinear_sum(u, V, t, ba, bb, M), (U, s))
    V.requires_grad_(True)
    bb.requires_grad_(True)
    fn = lambda v, b: exp_bilinear_sum(U.detach(), v, s.detach(), ba, b, M)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (V, bb))


def test_exp_bilinear_sum_rejects_m_requiring_grad():
    gen = torch.Generator().manual_seed(3)
    U, V, s, ba, bb, M = _ebs_inputs(gen, pd=2)
    with pytest.raises(ValueError, match="M"):
        exp_bilinear_sum(U, V, s, ba, bb, M.requires_grad_(True))


@pytest.mark.parametrize("m_lead", [None, (2,)], ids=["shared-M", "batched-M"])
def test_exp_bilinear_sum_blocking_gives_same_values_and_gradients(monkeypatch, m_lead):
    gen = torch.Generator().manual_seed(4)
    U, V, s, ba, bb, M = _ebs_inputs(gen, P=3, n=7, m=5, k=3, pd=2, m_lead=m_lead)
    weights = torch.randn(2, 3, generator=gen, dtype=DT)

    def run():
        leaves = [t.detach().clone().requires_grad_(True) for t in (U, V, s, ba, bb)]
        y = exp_bilinear_sum(*leaves, M)
        grads = torch.autograd.grad((y * weights).sum(), leaves)
        return y.detach(), grads

    y_ref, g_ref = run()
    # One block row is L * P * m * 8 bytes = 240 bytes: 300 bytes -> 1 row per block (7 blocks),
    # 1000 bytes -> 4 rows per block (blocks of 4 and 3).
    for block_bytes in (300, 1000):
        monkeypatch.setattr(se_mod, "BLOCK_BYTES", block_bytes)
        y_blk, g_blk = run()
        torch.testing.assert_close(y_blk, y_ref, rtol=1e-13, atol=1e-14)
        for a, b in zip(g_blk, g_ref, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(
        y_ref, _dense_exp_bilinear(U, V, s, ba, bb, M), rtol=1e-12, atol=1e-13
    )


# ---------------------------------------------------------------------- kernel and pairs
def test_se_ard_kernel_matches_definition():
    gen = torch.Generator().manual_seed(5)
    x1 = torch.randn(4, 3, generator=gen, dtype=DT)
    x2 = torch.randn(5, 3, generator=gen, dtype=DT)
    ell = 0.5 + torch.rand(2, 3, generator=gen, dtype=DT)
    sf2 = torch.tensor([0.7, 1.9], dtype=DT)
    K = se_ard_kernel(x1, x2, 1.0 / ell, sf2.log())
    assert K.shape == (2, 4, 5)
    for a in range(2):
        for i in range(4):
            for j in range(5):
                want = sf2[a] * torch.exp(-0.5 * (((x1[i] - x2[j]) / ell[a]) ** 2).sum())
                torch.testing.assert_close(K[a, i, j], want, rtol=1e-13, atol=0.0)


def test_pair_indices_and_matrix_index():
    ia, ib = pair_indices(3)
    pairs = list(zip(ia.tolist(), ib.tolist(), strict=True))
    # Every pair a <= b exactly once, the diagonal pairs first.
    assert sorted(pairs) == [(a, b) for a in range(3) for b in range(a, 3)]
    assert pairs[:3] == [(0, 0), (1, 1), (2, 2)]
    lookup = pair_to_matrix_index(3)
    for a in range(3):
        for b in range(3):
            assert pairs[int(lookup[a, b])] == (min(a, b), max(a, b))


# ---------------------------------------------------------------- se_moment_match vs gp0
def _terms_from_data(X, Y, ell, sf2, sn2, latent):
    """SETerms built in the test (explicit inverse) so the check covers se_moment_match alone."""
    inv_ell = 1.0 / ell
    K = se_ard_kernel(X, X, inv_ell, sf2.log()) + sn2[:, None, None] * torch.eye(
        X.shape[0], dtype=DT
    )
    inv_k = torch.linalg.inv(K)
    beta = (inv_k @ Y.T[..., None]).squeeze(-1)
    return SETerms(
        inputs=X,
        inv_lengthscales=inv_ell,
        log_signal_variance=sf2.log(),
        beta=beta,
        inv_k=inv_k if latent else None,
    )


@pytest.mark.parametrize("latent", [True, False])
@pytest.mark.parametrize("singular", [False, True])
def test_se_moment_match_matches_naive_gp0(gp0_reference, latent, singular):
    gen = torch.Generator().manual_seed(6)
    n, E, D = 9, 3, 2
    X = torch.randn(n, E, generator=gen, dtype=DT)
    Y = torch.randn(n, D, generator=gen, dtype=DT)
    ell = 0.7 + torch.rand(D, E, generator=gen, dtype=DT)
    sf2 = torch.tensor([0.8, 1.7], dtype=DT)
    sn2 = torch.tensor([0.05, 0.02], dtype=DT)
    m = 0.3 * torch.randn(E, generator=gen, dtype=DT)
    A = torch.randn(E, E if not singular else 1, generator=gen, dtype=DT)
    S = 0.4 * A @ A.T + (0.0 if singular else 0.1) * torch.eye(E, dtype=DT)
    terms = _terms_from_data(X, Y, ell, sf2, sn2, latent)
    mean, cov, cross = se_moment_match(m, S, terms)
    r_mean, r_cov, r_cross = gp0_reference(X, Y, ell, sf2, sn2, m, S, latent=latent)
    for got, want in ((mean, r_mean), (cov, r_cov), (cross, r_cross)):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9 * float(want.abs().max()))
