"""Tests of safe_pilco.policy.controllers: LinearController and RBFController."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from safe_pilco import LinearController, RBFController
from safe_pilco.moments.squash import squash

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")
N_MC = 200_000
SQUASHES = [(None, "sin"), (1.2, "sin"), (0.8, "sat")]
SQUASH_IDS = ["unsquashed", "sin", "sat"]


def _linear(max_action=None, kind="sin", D=3, F=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    ctrl = LinearController(D, F, max_action, kind, generator=gen)
    with torch.no_grad():
        ctrl.weight.copy_(torch.randn(F, D, generator=gen, dtype=DT))
        ctrl.bias.copy_(torch.randn(F, generator=gen, dtype=DT))
    return ctrl


def _rbf(max_action=None, kind="sin", D=2, F=2, N=10, seed=0):
    gen = torch.Generator().manual_seed(seed)
    ctrl = RBFController(D, F, N, max_action, kind, generator=gen)
    with torch.no_grad():
        ctrl.targets.copy_(torch.randn(N, F, generator=gen, dtype=DT))
        ctrl.log_lengthscales.copy_(0.3 * torch.randn(F, D, generator=gen, dtype=DT))
    return ctrl


def _unsquashed_twin(ctrl):
    """The same pre-squash map without saturation."""
    if isinstance(ctrl, LinearController):
        twin = LinearController(ctrl.state_dim, ctrl.action_dim)
    else:
        twin = RBFController(ctrl.state_dim, ctrl.action_dim, ctrl.num_basis)
    twin.load_state_dict(
        {k: v for k, v in ctrl.state_dict().items() if k != "max_action"}, strict=False
    )
    return twin


class _MomentMatch(nn.Module):
    """Wrapper so that torch.func.functional_call can swap the controller's parameters."""

    def __init__(self, ctrl):
        super().__init__()
        self.ctrl = ctrl

    def forward(self, mean, cov):
        return self.ctrl.moment_match(mean, cov)


# ----------------------------------------------------------------------- linear controller
def test_linear_unsquashed_closed_form():
    ctrl = _linear()
    gen = torch.Generator().manual_seed(1)
    m = torch.randn(3, generator=gen, dtype=DT)
    A = torch.randn(3, 3, generator=gen, dtype=DT)
    S = A @ A.T
    mean_u, cov_u, cross = ctrl.moment_match(m, S)
    W, b = ctrl.weight.detach(), ctrl.bias.detach()
    torch.testing.assert_close(mean_u, W @ m + b, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(cov_u, W @ S @ W.T, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(cross, S @ W.T, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(ctrl(m[None])[0], W @ m + b, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize(("max_action", "kind"), SQUASHES, ids=SQUASH_IDS)
def test_linear_monte_carlo(mc, random_spd, max_action, kind):
    """The pre-squash action is exactly Gaussian, so all three moments are exact."""
    ctrl = _linear(max_action, kind)
    with torch.no_grad():
        ctrl.weight.mul_(0.7)
    gen = torch.Generator().manual_seed(2)
    m = torch.tensor([0.2, -0.5, 0.4], dtype=DT)
    S = random_spd(3, gen, scale=0.5)
    mean_u, cov_u, cross = ctrl.moment_match(m, S)
    x = mc.sample(m, S, N_MC, gen)
    with torch.no_grad():
        u = ctrl(x)
    mc.assert_mean(u, mean_u)
    mc.assert_cov(u, u, cov_u)
    mc.assert_cov(x, u, cross)


# -------------------------------------------------------------------------- RBF controller
def test_rbf_unsquashed_monte_carlo(mc, random_spd):
    """Exact moments of the RBF network output (a GP mean, no latent variance)."""
    ctrl = _rbf()
    gen = torch.Generator().manual_seed(3)
    m = torch.tensor([0.3, -0.2], dtype=DT)
    S = random_spd(2, gen, scale=0.8)
    mean_u, cov_u, cross = ctrl.moment_match(m, S)
    x = mc.sample(m, S, N_MC, gen)
    with torch.no_grad():
        u = ctrl(x)
    mc.assert_mean(u, mean_u)
    mc.assert_cov(u, u, cov_u)
    mc.assert_cov(x, u, cross)


@pytest.mark.parametrize(("max_action", "kind"), SQUASHES[1:], ids=SQUASH_IDS[1:])
def test_rbf_squashed_monte_carlo_of_the_gaussian_approximation(mc, random_spd, max_action, kind):
    """Documented law: the pre-squash RBF output is matched to a Gaussian jointly with x (its
    moments are checked against the exact law in ``test_rbf_unsquashed_monte_carlo``), then the
    squashed moments are exact for that Gaussian. MC: sample (x, ũ) from that joint Gaussian."""
    ctrl = _rbf(max_action, kind)
    twin = _unsquashed_twin(ctrl)
    gen = torch.Generator().manual_seed(4)
    m = torch.tensor([0.3, -0.2], dtype=DT)
    S = random_spd(2, gen, scale=0.8)
    with torch.no_grad():
        m_pre, s_pre, c_pre = twin.moment_match(m, S)
        mean_u, cov_u, cross = ctrl.moment_match(m, S)
    joint_mean = torch.cat([m, m_pre])
    joint_cov = torch.cat([torch.cat([S, c_pre], 1), torch.cat([c_pre.T, s_pre], 1)], 0)
    xu = mc.sample(joint_mean, joint_cov, N_MC, gen)
    x, u = xu[:, :2], squash(xu[:, 2:], ctrl.max_action, kind)
    mc.assert_mean(u, mean_u)
    mc.assert_cov(u, u, cov_u)
    mc.assert_cov(x, u, cross)


@pytest.mark.parametrize(("max_action", "kind"), SQUASHES, ids=SQUASH_IDS)
@pytest.mark.parametrize("family", ["linear", "rbf"])
def test_zero_cov_gives_the_pointwise_action(family, max_action, kind):
    ctrl = (_linear if family == "linear" else _rbf)(max_action, kind)
    x = torch.randn(4, ctrl.state_dim, generator=torch.Generator().manual_seed(5), dtype=DT)
    zeros = torch.zeros(4, ctrl.state_dim, ctrl.state_dim, dtype=DT)
    with torch.no_grad():
        mean_u, cov_u, cross = ctrl.moment_match(x, zeros)
        u = ctrl(x)
    torch.testing.assert_close(mean_u, u, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(cov_u, torch.zeros_like(cov_u), rtol=0, atol=1e-10)
    torch.testing.assert_close(cross, torch.zeros_like(cross), rtol=0, atol=0)


@pytest.mark.parametrize(("max_action", "kind"), SQUASHES, ids=SQUASH_IDS)
@pytest.mark.parametrize("family", ["linear", "rbf"])
def test_batched_matches_loop(random_spd, family, max_action, kind):
    ctrl = (_linear if family == "linear" else _rbf)(max_action, kind)
    D = ctrl.state_dim
    gen = torch.Generator().manual_seed(6)
    means = torch.randn(3, D, generator=gen, dtype=DT)
    covs = torch.stack([random_spd(D, gen, scale=s) for s in (0.1, 0.5, 1.5)])
    with torch.no_grad():
        batched = ctrl.moment_match(means, covs)
        for k in range(3):
            single = ctrl.moment_match(means[k], covs[k])
            for got, want in zip(batched, single, strict=True):
                torch.testing.assert_close(
                    got[k], want, rtol=1e-12, atol=1e-12 * float(want.abs().max())
                )


@pytest.mark.parametrize(("max_action", "kind"), SQUASHES, ids=SQUASH_IDS)
@pytest.mark.parametrize("family", ["linear", "rbf"])
def test_moment_match_gradcheck_inputs_and_parameters(family, max_action, kind):
    if family == "linear":
        ctrl = _linear(max_action, kind, D=2, F=2)
    else:
        ctrl = _rbf(max_action, kind, D=2, F=2, N=3)
    gen = torch.Generator().manual_seed(7)
    m = (0.3 * torch.randn(2, generator=gen, dtype=DT)).requires_grad_(True)
    L = (0.4 * torch.randn(2, 2, generator=gen, dtype=DT)).requires_grad_(True)
    names = [name for name, _ in ctrl.named_parameters()]
    params = [p.detach().clone().requires_grad_(True) for _, p in ctrl.named_parameters()]
    wrapper = _MomentMatch(ctrl)

    def fn(mean, chol, *values):
        cov = chol @ chol.T + 0.05 * torch.eye(2, dtype=DT)
        swapped = {f"ctrl.{name}": v for name, v in zip(names, values, strict=True)}
        return torch.func.functional_call(wrapper, swapped, (mean, cov))

    assert torch.autograd.gradcheck(fn, (m, L, *params))


# ----------------------------------------------------------------------- __call__ and init
@pytest.mark.parametrize("kind", ["sin", "sat"])
@pytest.mark.parametrize("family", ["linear", "rbf"])
def test_call_of_squashed_controller_is_bounded(family, kind):
    e = torch.tensor([0.5, 2.0], dtype=DT)
    ctrl = (_linear if family == "linear" else _rbf)(e, kind)
    with torch.no_grad():
        for p in ctrl.parameters():
            p.mul_(5.0)  # large pre-squash actions
        x = 4.0 * torch.randn(
            5000, ctrl.state_dim, generator=torch.Generator().manual_seed(8), dtype=DT
        )
        u = ctrl(x)
        pre = ctrl.pre_squash(x)
    assert u.shape == (5000, 2)
    assert bool((u.abs() <= e * (1 + 1e-12)).all())
    assert bool((pre.abs() > e).any())  # the bound is active, not trivially met
    torch.testing.assert_close(u, squash(pre, e, kind), rtol=0, atol=0)


def test_linear_randomize_changes_parameters():
    ctrl = LinearController(3, 2, generator=torch.Generator().manual_seed(9))
    before = ctrl.weight.detach().clone()
    with torch.no_grad():
        ctrl.bias.fill_(0.7)
    ctrl.randomize(torch.Generator().manual_seed(10))
    assert not torch.equal(ctrl.weight.detach(), before)
    assert bool((ctrl.weight != 0).all())
    torch.testing.assert_close(ctrl.bias.detach(), torch.zeros(2, dtype=DT), rtol=0, atol=0)
    # Seeded: the same generator seed reproduces the draw.
    other = LinearController(3, 2, generator=torch.Generator().manual_seed(10))
    torch.testing.assert_close(ctrl.weight.detach(), other.weight.detach(), rtol=0, atol=0)


def test_rbf_randomize_changes_parameters():
    ctrl = RBFController(2, 1, 6, generator=torch.Generator().manual_seed(11))
    before = {k: v.detach().clone() for k, v in ctrl.named_parameters()}
    with torch.no_grad():
        ctrl.log_lengthscales.fill_(0.5)
    ctrl.randomize(torch.Generator().manual_seed(12))
    assert not torch.equal(ctrl.centres.detach(), before["centres"])
    assert not torch.equal(ctrl.targets.detach(), before["targets"])
    torch.testing.assert_close(
        ctrl.log_lengthscales.detach(), torch.zeros(1, 2, dtype=DT), rtol=0, atol=0
    )


def test_rbf_centres_are_drawn_from_the_initial_distribution(mc):
    m0 = torch.tensor([1.0, -2.0, 0.5], dtype=DT)
    A = torch.tensor([[0.5, 0.0, 0.0], [0.3, 0.2, 0.0], [-0.1, 0.4, 0.3]], dtype=DT)
    S0 = A @ A.T
    ctrl = RBFController(
        3, 1, 20_000, initial_mean=m0, initial_cov=S0, generator=torch.Generator().manual_seed(13)
    )
    c = ctrl.centres.detach()
    mc.assert_mean(c, m0)
    mc.assert_cov(c, c, S0)
    # Targets ~ 0.1 N(0, 1).
    t = ctrl.targets.detach()
    mc.assert_mean(t, torch.zeros(1, dtype=DT))
    mc.assert_cov(t, t, torch.full((1, 1), 0.01, dtype=DT))


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("family", ["linear", "rbf"])
def test_moment_match_and_call_reject_bad_input(family):
    ctrl = LinearController(3, 1) if family == "linear" else RBFController(3, 1, 4)
    m, S = torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT)
    with pytest.raises(ValueError, match=r"mean: expected shape \(\.\.\., 3\) .*got \(2,\)"):
        ctrl.moment_match(torch.zeros(2, dtype=DT), S)
    with pytest.raises(ValueError, match=r"cov: expected shape \(\.\.\., 3, 3\) .*got \(3, 2\)"):
        ctrl.moment_match(m, torch.zeros(3, 2, dtype=DT))
    with pytest.raises(
        ValueError, match=r"cov: covariance of shape \(3, 3\) is not positive semi-definite"
    ):
        ctrl.moment_match(m, -S)
    with pytest.raises(ValueError, match="mean: expected finite values"):
        ctrl.moment_match(torch.tensor([math.nan, 0.0, 0.0], dtype=DT), S)
    with pytest.raises(ValueError, match=r"mean \(2, 3\) and cov \(5, 3, 3\)"):
        ctrl.moment_match(torch.zeros(2, 3, dtype=DT), S.expand(5, 3, 3))
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 3\) .*got \(4, 2\)"):
        ctrl(torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ValueError, match="x: expected finite values"):
        ctrl(torch.tensor([[0.0, math.inf, 0.0]], dtype=DT))


def test_constructors_reject_bad_arguments():
    with pytest.raises(ValueError, match="state_dim, action_dim"):
        LinearController(0, 1)
    with pytest.raises(ValueError, match="squash"):
        LinearController(2, 1, 1.0, "tanh")  # type: ignore[arg-type]
    with pytest.raises(
        ValueError, match=r"max_action: expected a scalar or shape \(2,\), got \(3,\)"
    ):
        LinearController(2, 2, torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="max_action: expected all entries > 0"):
        LinearController(2, 2, torch.tensor([1.0, -1.0], dtype=DT))
    with pytest.raises(ValueError, match="num_basis"):
        RBFController(2, 1, 0)
    with pytest.raises(ValueError, match="initial_cov: covariance of shape"):
        RBFController(2, 1, 3, initial_cov=torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=DT))
    with pytest.raises(ValueError, match=r"initial_mean: expected shape \(\.\.\., 2\)"):
        RBFController(2, 1, 3, initial_mean=torch.zeros(3, dtype=DT))


# ---------------------------------------------------------------- constructor parameters
def test_rbf_constructor_takes_the_initial_parameters() -> None:
    gen = torch.Generator().manual_seed(0)
    C = torch.randn(5, 2, generator=gen, dtype=DT)
    Y = torch.randn(5, 3, generator=gen, dtype=DT)
    ell = torch.rand(3, 2, generator=gen, dtype=DT) + 0.5
    ctrl = RBFController(2, 3, centres=C, targets=Y, lengthscales=ell)
    assert ctrl.num_basis == 5
    assert torch.equal(ctrl.centres.detach(), C) and torch.equal(ctrl.targets.detach(), Y)
    torch.testing.assert_close(ctrl.log_lengthscales.detach().exp(), ell, rtol=1e-15, atol=0)
    shared = RBFController(2, 3, 5, centres=C, lengthscales=torch.tensor([0.5, 2.0], dtype=DT))
    torch.testing.assert_close(
        shared.log_lengthscales.detach().exp(), torch.tensor([[0.5, 2.0]] * 3, dtype=DT)
    )
    # what is not given is drawn as before (same generator, same draws)
    drawn = RBFController(2, 3, 5, generator=torch.Generator().manual_seed(7))
    partial = RBFController(2, 3, 5, targets=Y, generator=torch.Generator().manual_seed(7))
    assert torch.equal(partial.centres, drawn.centres) and torch.equal(partial.targets.detach(), Y)


def test_linear_constructor_takes_weight_and_bias() -> None:
    W = torch.tensor([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0]], dtype=DT)
    b = torch.tensor([0.25, -0.75], dtype=DT)
    ctrl = LinearController(3, 2, weight=W, bias=b)
    x = torch.tensor([[0.3, -0.1, 2.0], [1.0, 1.0, 1.0]], dtype=DT)
    torch.testing.assert_close(ctrl(x), x @ W.T + b, rtol=1e-15, atol=1e-15)
    only_w = LinearController(3, 2, weight=W.tolist())  # lists are accepted
    assert torch.equal(only_w.weight.detach(), W) and torch.equal(only_w.bias.detach(), 0 * b)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: RBFController(2, 1, 3, centres=torch.zeros(4, 2)), r"centres: expected shape \(N, D\) = \(3, 2\), got \(4, 2\)"),
        (lambda: RBFController(2, 1, centres=torch.zeros(4, 3)), r"centres: expected shape \(N, D\) = \(4, 2\), got \(4, 3\)"),
        (lambda: RBFController(2, 2, 3, targets=torch.zeros(3, 1)), r"targets: expected shape \(N, F\) = \(3, 2\), got \(3, 1\)"),
        (lambda: RBFController(2, 1, 3, lengthscales=torch.ones(2, 2)), r"lengthscales: expected shape \(F, D\) = \(1, 2\) or \(D,\) = \(2,\), got \(2, 2\)"),
        (lambda: RBFController(2, 1, 3, lengthscales=[1.0, -1.0]), r"lengthscales: expected all entries > 0"),
        (lambda: RBFController(2, 1, 3, centres=[[0.0, math.nan]] * 3), r"centres: expected finite values"),
        (lambda: RBFController(2, 1), r"num_basis: expected an integer >= 1 \(or centres/targets"),
        (lambda: LinearController(2, 1, weight=torch.zeros(2, 2)), r"weight: expected shape \(F, D\) = \(1, 2\), got \(2, 2\)"),
        (lambda: LinearController(2, 3, bias=torch.zeros(2)), r"bias: expected shape \(F,\) = \(3,\), got \(2,\)"),
        (lambda: RBFController.from_pilco_matlab(torch.zeros(3, 2), torch.zeros(3, 1), torch.zeros(3)), r"hyp: expected shape \(D \+ 2, F\) = \(4, 1\)"),
    ],
    ids=["centres-N", "centres-D", "targets", "lengthscales-shape", "lengthscales-sign", "centres-nan", "num-basis", "weight", "bias", "hyp"],
)  # fmt: skip
def test_bad_initial_parameters_give_one_line_errors(build, message) -> None:
    with pytest.raises(ValueError, match="^" + message) as info:
        build()
    assert "\n" not in str(info.value)
