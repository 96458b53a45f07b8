"""The pilco-matlab conventions of the policy layer (docs/porting.md), checked on numbers.

Expected values are computed here from pilco-matlab's formulas: ``congp`` (a deterministic GP
mean with unit signal variance and noise std 0.01), ``conlin`` (``w x + b``), ``gSat``,
``gTrig``'s interleaved ``[sin θ_i, cos θ_i]`` moments, ``lossSat`` and ``value.m``'s discount
``γ^t``.
"""

from __future__ import annotations

import math

import pytest
import torch

from safe_pilco import MGPR, PILCO, LinearController, RBFController, SaturatingCost
from safe_pilco.moments.trig import trig_moments
from safe_pilco.policy.features import StateFeatures

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")


# ------------------------------------------------------------------- congp, conlin, gSat
def _congp(inputs: torch.Tensor, targets: torch.Tensor, hyp: torch.Tensor, x: torch.Tensor):
    """pilco-matlab's ``congp`` at deterministic states ``x: (m, d)``: the GP mean with
    ``σ_f = 1`` and ``σ_n = 0.01`` whatever the last two rows of ``hyp`` say."""
    d = inputs.shape[1]
    out = []
    for f in range(targets.shape[1]):
        ell = hyp[:d, f].exp()

        def k(p, q, ell=ell):
            return torch.exp(-0.5 * ((p[:, None, :] - q[None, :, :]) / ell).square().sum(-1))

        K = k(inputs, inputs) + 0.01**2 * torch.eye(inputs.shape[0], dtype=DT)
        out.append(k(x, inputs) @ torch.linalg.solve(K, targets[:, f]))
    return torch.stack(out, -1)


def _policy_p(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    inputs = torch.randn(8, 3, generator=gen, dtype=DT)
    targets = torch.randn(8, 2, generator=gen, dtype=DT)
    hyp = torch.cat(
        [torch.rand(3, 2, generator=gen, dtype=DT).add(0.5).log(), torch.zeros(2, 2, dtype=DT)]
    )
    hyp[-1] = math.log(0.01)
    return inputs, targets, hyp


def test_from_pilco_matlab_computes_congp_and_gsat() -> None:
    inputs, targets, hyp = _policy_p()
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    pre = _congp(inputs, targets, hyp, x)
    ctrl = RBFController.from_pilco_matlab(inputs, targets, hyp)
    torch.testing.assert_close(ctrl(x), pre, rtol=1e-10, atol=1e-12)
    max_u = torch.tensor([2.0, 0.5], dtype=DT)
    sat = RBFController.from_pilco_matlab(inputs, targets, hyp, max_u, "sat")
    expected = max_u * (9 * torch.sin(pre) + torch.sin(3 * pre)) / 8  # gSat
    torch.testing.assert_close(sat(x), expected, rtol=1e-10, atol=1e-12)


def test_from_pilco_matlab_ignores_the_signal_and_noise_rows_as_congp_does() -> None:
    inputs, targets, hyp = _policy_p()
    other = hyp.clone()
    other[-2:] = torch.tensor([[1.0, -2.0], [0.3, -1.0]], dtype=DT)
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=DT)
    a = RBFController.from_pilco_matlab(inputs, targets, hyp)(x)
    b = RBFController.from_pilco_matlab(inputs, targets, other)(x)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(b, _congp(inputs, targets, other, x), rtol=1e-10, atol=1e-12)


def test_the_controller_factor_is_pilco_matlabs_inv_s_times_cov() -> None:
    """conlin returns ``C = w'``; every controller's factor ``C`` solves ``S C = Cov[x, u]``."""
    W = torch.tensor([[1.0, -2.0, 0.5]], dtype=DT)
    lin = LinearController(3, 1, weight=W, bias=[0.1])
    m = torch.tensor([0.2, -0.1, 0.3], dtype=DT)
    S = torch.tensor([[0.3, 0.05, 0.0], [0.05, 0.2, -0.04], [0.0, -0.04, 0.25]], dtype=DT)
    _, _, C = lin.moment_matcher()(m, S)
    torch.testing.assert_close(C, W.T, rtol=0, atol=0)
    inputs, targets, hyp = _policy_p()
    for ctrl in (RBFController.from_pilco_matlab(inputs, targets, hyp, 1.5, "sat"), lin):
        _, _, C = ctrl.moment_matcher()(m, S)
        _, _, cross = ctrl.moment_match(m, S)
        torch.testing.assert_close(C, torch.linalg.solve(S, cross), rtol=1e-9, atol=1e-12)


# -------------------------------------------------------------------------- gTrig ordering
def _interleaved(x: torch.Tensor, angi0: list[int]) -> torch.Tensor:
    """pilco-matlab's augmented state ``[x, sin θ_1, cos θ_1, sin θ_2, cos θ_2, …]``."""
    pairs = [torch.stack([torch.sin(x[..., i]), torch.cos(x[..., i])], -1) for i in angi0]
    return torch.cat([x, *pairs], -1)


def test_features_from_pilco_matlab_read_its_interleaved_state() -> None:
    # a double pendulum on a cart: x = [x, ẋ, θ̇₁, θ̇₂, θ₁, θ₂], angi = [5 6]
    poli = [1, 2, 3, 4, 7, 8, 9, 10]
    dyni = [2, 3, 4, 7, 8, 9, 10]
    feats = StateFeatures.from_pilco_matlab(6, [5, 6], poli=poli, dyni=dyni)
    x = torch.randn(5, 6, generator=torch.Generator().manual_seed(3), dtype=DT)
    aug = _interleaved(x, [4, 5])
    torch.testing.assert_close(feats.features(x)[:, list(feats.pilco_matlab_order())], aug)
    torch.testing.assert_close(feats.policy_input(x), aug[:, [i - 1 for i in poli]])
    u = torch.randn(5, 1, generator=torch.Generator().manual_seed(4), dtype=DT)
    torch.testing.assert_close(
        feats.model_input(x, u), torch.cat([aug[:, [i - 1 for i in dyni]], u], -1)
    )
    with pytest.raises(ValueError, match=r"^poli: expected 1-based indices in \[1, 10\]"):
        StateFeatures.from_pilco_matlab(6, [5, 6], poli=[0, 1])
    with pytest.raises(ValueError, match=r"^angi: expected 1-based indices in \[1, 6\]"):
        StateFeatures.from_pilco_matlab(6, [7])


def test_trig_moments_permuted_are_gtrigs_interleaved_moments() -> None:
    """Mean, covariance and ``inv(v) * cov`` in gTrig's order from its own formulas."""
    m = torch.tensor([0.3, 1.1, -0.4], dtype=DT)
    S = torch.tensor([[0.2, 0.05, 0.03], [0.05, 0.4, -0.1], [0.03, -0.1, 0.3]], dtype=DT)
    angi0 = [1, 2]
    order = list(StateFeatures(3, tuple(angi0)).pilco_matlab_order())
    mean, cov, cross = trig_moments(m, S, angi0)
    mean, cov, cross = mean[order], cov[order][:, order], cross[:, order]
    # gTrig: M(Is) = e^{-v/2} sin m, M(Ic) = e^{-v/2} cos m, interleaved
    mi, vi = m[angi0], S[angi0][:, angi0]
    damp = torch.exp(-vi.diagonal() / 2)
    M = torch.stack([damp * torch.sin(mi), damp * torch.cos(mi)], -1).reshape(-1)
    torch.testing.assert_close(mean[3:], M, rtol=1e-14, atol=1e-15)
    # V(Is, Ic) = ½ [(e^{lq+v} - q) sin(m_i - m_j) + (e^{lq-v} - q) sin(m_i + m_j)]
    lq = -(vi.diagonal()[:, None] + vi.diagonal()[None, :]) / 2
    q = lq.exp()
    d, s = mi[:, None] - mi[None, :], mi[:, None] + mi[None, :]
    v_sc = ((lq + vi).exp() - q) * torch.sin(d) + ((lq - vi).exp() - q) * torch.sin(s)
    v_ss = ((lq + vi).exp() - q) * torch.cos(d) - ((lq - vi).exp() - q) * torch.cos(s)
    v_cc = ((lq + vi).exp() - q) * torch.cos(d) + ((lq - vi).exp() - q) * torch.cos(s)
    Is, Ic = [3, 5], [4, 6]
    torch.testing.assert_close(cov[Is][:, Ic], v_sc / 2, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(cov[Is][:, Is], v_ss / 2, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(cov[Ic][:, Ic], v_cc / 2, rtol=1e-12, atol=1e-14)
    # gTrig's C = inv(v) * cov: C(i, Is) = diag(M(Ic)), C(i, Ic) = diag(-M(Is))
    C = torch.zeros(3, 4, dtype=DT)
    C[angi0, [0, 2]] = M[[1, 3]]
    C[angi0, [1, 3]] = -M[[0, 2]]
    torch.testing.assert_close(cross[:, 3:], S @ C, rtol=1e-13, atol=1e-15)


# --------------------------------------------------------------------------------- discount
def test_pilco_matlab_discounts_one_step_more() -> None:
    """value.m: ``J = Σ_{t=1..H} γ^t E[c(x_t)]``; safe_pilco: ``Σ_t γ^{t-1} E[c(x_t)]``, so
    pilco-matlab's value is ``γ`` times safe_pilco's (the same minimiser)."""
    gen = torch.Generator().manual_seed(5)
    xu = 2 * torch.rand(40, 2, generator=gen, dtype=DT) - 1
    model = MGPR(xu, 0.2 * xu[:, 1:] - 0.1 * xu[:, :1], noise_variance=1e-4)
    one = torch.ones(1, dtype=DT)
    ctrl = LinearController(1, 1, weight=[[-0.5]], bias=[0.1])
    cost = SaturatingCost(0.3 * one, 4 * one)
    gamma, H = 0.8, 4
    pilco = PILCO(model, ctrl, cost, H, 0.5 * one, 0.01 * torch.eye(1, dtype=DT), discount=gamma)
    with torch.no_grad():
        per_step = pilco.expected_cost(per_step=True)  # E[c(x_t)], t = 1..H
        J = pilco.expected_cost()
        means, covs = pilco.propagate()
    assert per_step.shape == (H,)
    torch.testing.assert_close(per_step, cost.expected(means[1:], covs[1:]), rtol=1e-13, atol=0)
    safe_pilco_value = sum(gamma ** (t - 1) * per_step[t - 1] for t in range(1, H + 1))
    pilco_matlab_value = sum(gamma**t * per_step[t - 1] for t in range(1, H + 1))
    torch.testing.assert_close(J, safe_pilco_value, rtol=1e-14, atol=0)
    torch.testing.assert_close(pilco_matlab_value, gamma * J, rtol=1e-14, atol=0)
    assert not torch.isclose(pilco_matlab_value, J)  # the two conventions differ here


# ---------------------------------------------------------------------------- lossSat
def test_saturating_cost_is_loss_sat() -> None:
    """lossSat's ``L = 1 - |I + SW|^{-½} exp(-½ (m - z)ᵀ W (I + SW)⁻¹ (m - z))`` and its
    variance ``r2 - (1 - L)²`` with ``r2 = |I + 2SW|^{-½} exp(-(m - z)ᵀ W (I + 2SW)⁻¹ (m - z))``."""
    z = torch.tensor([0.5, -1.0, 0.2], dtype=DT)
    G = torch.tensor([[1.0, 0.3, 0.0], [0.0, 0.8, 0.4], [0.2, 0.0, 0.5]], dtype=DT)
    W = G.T @ G
    m = torch.tensor([0.1, -0.6, 0.9], dtype=DT)
    S = torch.tensor([[0.3, 0.05, 0.0], [0.05, 0.2, -0.04], [0.0, -0.04, 0.25]], dtype=DT)
    eye = torch.eye(3, dtype=DT)
    d = m - z
    i_spw = W @ torch.linalg.inv(eye + S @ W)  # pilco-matlab's W/(eye(D)+SW)
    L = 1 - torch.exp(-d @ i_spw @ d / 2) / torch.linalg.det(eye + S @ W).sqrt()
    i2_spw = W @ torch.linalg.inv(eye + 2 * S @ W)
    r2 = torch.exp(-d @ i2_spw @ d) / torch.linalg.det(eye + 2 * S @ W).sqrt()
    exp_c, var_c = SaturatingCost(z, W).expected(m, S, return_variance=True)
    torch.testing.assert_close(exp_c, L, rtol=1e-13, atol=0)
    torch.testing.assert_close(var_c, r2 - (1 - L) ** 2, rtol=1e-11, atol=0)
