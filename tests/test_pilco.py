"""Tests of safe_pilco.pilco: propagation, expected cost and policy search."""

from __future__ import annotations

import copy
import math
import warnings

import pytest
import torch
from torch import nn

from safe_pilco import (
    MGPR,
    PILCO,
    LinearController,
    QuadraticCost,
    RBFController,
    SaturatingCost,
    propagate_step,
)

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")
N_MC = 300_000


def _pilco(make_mgpr, controller=None, horizon=4, m0=None, S0=None, *, n=20, seed=0, **kwargs):
    """D = 2 states, F = 1 action: the model maps [x, u] (E = 3) to Δ (2 outputs)."""
    model = make_mgpr(n=n, E=3, D=2, seed=seed)
    if controller is None:
        controller = LinearController(2, 1, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            controller.weight.copy_(torch.tensor([[-0.6, 0.4]], dtype=DT))
            controller.bias.copy_(torch.tensor([0.2], dtype=DT))
    cost = SaturatingCost(torch.zeros(2, dtype=DT), torch.tensor([1.0, 2.0], dtype=DT))
    m0 = torch.tensor([0.3, -0.2], dtype=DT) if m0 is None else m0
    S0 = torch.tensor([[0.2, 0.05], [0.05, 0.1]], dtype=DT) if S0 is None else S0
    return PILCO(model, controller, cost, horizon, m0, S0, **kwargs)


# --------------------------------------------------------------------------- propagation
def test_propagate_shapes_and_initial_step(make_mgpr):
    pilco = _pilco(make_mgpr, horizon=4)
    means, covs = pilco.propagate()
    assert means.shape == (5, 2) and covs.shape == (5, 2, 2)
    torch.testing.assert_close(means[0], pilco.initial_mean, rtol=0, atol=0)
    torch.testing.assert_close(covs[0], pilco.initial_cov, rtol=0, atol=0)
    torch.testing.assert_close(covs, covs.transpose(-1, -2), rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(covs.detach()).min()) > 0.0
    short_means, short_covs = pilco.propagate(horizon=2)
    assert short_means.shape == (3, 2) and short_covs.shape == (3, 2, 2)
    torch.testing.assert_close(short_means, means[:3], rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(short_covs, covs[:3], rtol=1e-14, atol=1e-15)


def test_propagate_batched_over_initial_distributions_matches_loop(make_mgpr, random_spd):
    gen = torch.Generator().manual_seed(1)
    m0 = torch.randn(3, 2, generator=gen, dtype=DT)
    S0 = torch.stack([random_spd(2, gen, scale=s) for s in (0.05, 0.2, 0.6)])
    pilco = _pilco(make_mgpr, horizon=3, m0=m0, S0=S0)
    means, covs = pilco.propagate()
    assert means.shape == (3, 4, 2) and covs.shape == (3, 4, 2, 2)
    costs = pilco.expected_cost()
    assert costs.shape == (3,)
    for k in range(3):
        pilco.set_initial_state(m0[k], S0[k])
        m_k, S_k = pilco.propagate()
        torch.testing.assert_close(means[k], m_k, rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(covs[k], S_k, rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(costs[k], pilco.expected_cost(), rtol=1e-12, atol=1e-14)


def test_one_step_propagation_monte_carlo(make_mgpr, mc):
    """Exact one-step law of the moment-matched model.

    x1 = x0 + Δ with Δ | x̃ ~ N(μ(x̃), diag σ²(x̃)), x̃ = [x0, u], μ, σ² = MGPR.predict.

    With a linear unsquashed controller u = W x0 + b the moment-matched mean and covariance of
    x1 are the exact moments of this law (no Gaussian approximation enters one step).
    """
    pilco = _pilco(make_mgpr, horizon=1, n=30, seed=2)
    means, covs = pilco.propagate(horizon=1)
    gen = torch.Generator().manual_seed(3)
    x0 = mc.sample(pilco.initial_mean, pilco.initial_cov, N_MC, gen)
    W, b = pilco.controller.weight.detach(), pilco.controller.bias.detach()
    u = x0 @ W.T + b
    mu, var = pilco.model.predict(torch.cat([x0, u], -1))
    delta = mu + var.sqrt() * torch.randn(mu.shape, generator=gen, dtype=DT)
    x1 = x0 + delta
    mc.assert_mean(x1, means[1])
    mc.assert_cov(x1, x1, covs[1])


def test_propagate_step_composes_controller_and_model_moments(make_mgpr, random_spd):
    """The documented steps, with an RBF controller with sine squashing (public moment maps)."""
    gen = torch.Generator().manual_seed(4)
    ctrl = RBFController(2, 1, 5, max_action=1.5, generator=gen)
    with torch.no_grad():
        ctrl.targets.copy_(torch.randn(5, 1, generator=gen, dtype=DT))
    model = make_mgpr(n=20, E=3, D=2, seed=5)
    m = torch.tensor([0.1, 0.4], dtype=DT)
    S = random_spd(2, gen, scale=0.3)
    with torch.no_grad():
        new_m, new_S = propagate_step(m, S, ctrl.moment_matcher(), model.posterior_terms())
        m_u, s_u, c_xu = ctrl.moment_match(m, S)
        joint_m = torch.cat([m, m_u])
        joint_S = torch.cat([torch.cat([S, c_xu], 1), torch.cat([c_xu.T, s_u], 1)], 0)
        m_d, s_d, c_d = model.moment_match(joint_m, joint_S)
    torch.testing.assert_close(new_m, m + m_d, rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(new_S, S + s_d + c_d[:2] + c_d[:2].T, rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------- the cost
def test_expected_cost_is_the_sum_over_steps_1_to_T(make_mgpr):
    pilco = _pilco(make_mgpr, horizon=4)
    means, covs = pilco.propagate()
    with torch.no_grad():
        per_step = torch.stack([pilco.cost.expected(means[t], covs[t]) for t in range(1, 5)])
        variances = torch.stack(
            [pilco.cost.expected(means[t], covs[t], return_variance=True)[1] for t in range(1, 5)]
        )
        total = pilco.expected_cost()
        steps = pilco.expected_cost(per_step=True)
        total_v, var_v = pilco.expected_cost(return_variance=True)
    torch.testing.assert_close(total, per_step.sum(), rtol=1e-13, atol=0)
    torch.testing.assert_close(steps, per_step, rtol=1e-13, atol=0)
    torch.testing.assert_close(total_v, total, rtol=1e-13, atol=0)
    torch.testing.assert_close(var_v, variances, rtol=1e-13, atol=0)


def test_discount(make_mgpr):
    gamma = 0.7
    pilco = _pilco(make_mgpr, horizon=4, discount=gamma)
    with torch.no_grad():
        steps = pilco.expected_cost(per_step=True)  # undiscounted, (T,)
        total = pilco.expected_cost()
    want = sum(gamma**t * steps[t] for t in range(4))  # γ^(t-1) for t = 1..T
    torch.testing.assert_close(total, want, rtol=1e-13, atol=0)
    undiscounted = _pilco(make_mgpr, horizon=4)
    with torch.no_grad():
        torch.testing.assert_close(
            undiscounted.expected_cost(per_step=True), steps, rtol=1e-13, atol=0
        )


class _ExpectedCost(nn.Module):
    def __init__(self, pilco):
        super().__init__()
        self.ctrl = pilco.controller
        self.pilco = pilco

    def forward(self):
        return self.pilco.expected_cost()


@pytest.mark.parametrize("family", ["linear", "rbf-sin"])
def test_expected_cost_gradcheck_wrt_controller_parameters(make_mgpr, family):
    gen = torch.Generator().manual_seed(6)
    if family == "linear":
        ctrl = LinearController(2, 1, generator=gen)
    else:
        ctrl = RBFController(2, 1, 3, max_action=1.0, generator=gen)
    pilco = _pilco(make_mgpr, controller=ctrl, horizon=3, n=8, seed=7)
    wrapper = _ExpectedCost(pilco)
    names = [name for name, _ in ctrl.named_parameters()]
    params = [p.detach().clone().requires_grad_(True) for _, p in ctrl.named_parameters()]

    def fn(*values):
        swapped = {f"ctrl.{name}": v for name, v in zip(names, values, strict=True)}
        return torch.func.functional_call(wrapper, swapped, ())

    assert torch.autograd.gradcheck(fn, params)


# ------------------------------------------------------------------------- policy search
def _toy_linear_system():
    """x' = x + 0.5 u learned by a GP; deadbeat gain u = -2 x reaches the origin in one step."""
    gen = torch.Generator().manual_seed(8)
    X = 4.0 * torch.rand(40, 2, generator=gen, dtype=DT) - 2.0
    Y = 0.5 * X[:, 1:] + 0.01 * torch.randn(40, 1, generator=gen, dtype=DT)
    model = MGPR(
        X,
        Y,
        lengthscales=torch.tensor([3.0, 3.0], dtype=DT),
        signal_variance=1.0,
        noise_variance=1e-4,
    )
    cost = SaturatingCost(torch.zeros(1, dtype=DT), torch.tensor([4.0], dtype=DT))
    ctrl = LinearController(1, 1, generator=torch.Generator().manual_seed(100))
    pilco = PILCO(
        model, ctrl, cost, 5, torch.tensor([1.0], dtype=DT), torch.tensor([[0.01]], dtype=DT)
    )
    return pilco


def test_optimize_policy_decreases_cost_and_keeps_the_best_restart():
    pilco = _toy_linear_system()
    with torch.no_grad():
        start = float(pilco.expected_cost())
    result = pilco.optimize_policy(maxiter=5, restarts=3, seed=1)
    assert len(result.restart_costs) == 3
    assert result.expected_cost == min(result.restart_costs)
    assert result.best_restart == result.restart_costs.index(min(result.restart_costs))
    # Short runs end at different costs and the last restart is not the best, so the kept
    # parameters must have been restored.
    assert result.best_restart != 2
    assert result.restart_costs[2] > result.expected_cost
    with torch.no_grad():
        after = float(pilco.expected_cost())
    assert after == pytest.approx(result.expected_cost, rel=1e-12, abs=0)
    assert result.expected_cost < start
    assert result.evaluations >= 3


def test_optimize_policy_averages_over_initial_distributions():
    pilco = _toy_linear_system()
    pilco.set_initial_state(
        torch.tensor([[1.0], [-0.5]], dtype=DT), torch.tensor([[0.01]], dtype=DT)
    )
    with torch.no_grad():
        start = pilco.expected_cost()
    assert start.shape == (2,)
    result = pilco.optimize_policy(maxiter=4, restarts=1)
    with torch.no_grad():
        after = pilco.expected_cost()
    assert result.expected_cost == pytest.approx(float(after.mean()), rel=1e-12, abs=0)
    assert result.expected_cost < float(start.mean())


def test_optimize_policy_finds_the_deadbeat_gain():
    pilco = _toy_linear_system()
    result = pilco.optimize_policy(maxiter=30, restarts=1)
    assert result.best_restart == 0
    assert result.expected_cost < 0.01
    assert float(pilco.controller.weight.detach()) == pytest.approx(-2.0, abs=0.1)


# ------------------------------------------------------------------------------ bad input
def test_constructor_rejects_mismatched_parts(make_mgpr):
    model = make_mgpr(n=10, E=3, D=2)
    cost = QuadraticCost(torch.zeros(2, dtype=DT), torch.ones(2, dtype=DT))
    m0, S0 = torch.zeros(2, dtype=DT), torch.eye(2, dtype=DT)
    with pytest.raises(
        ValueError, match=r"model: expected inputs .* of size 2 \+ 2 = 4 .*got input_dim=3"
    ):
        PILCO(model, LinearController(2, 2), cost, 3, m0, S0)
    with pytest.raises(
        ValueError,
        match=r"model: .* of size 3 \+ 1 = 4 and 3 outputs.* got input_dim=3, output_dim=2",
    ):
        PILCO(
            model,
            LinearController(3, 1),
            QuadraticCost(torch.zeros(3, dtype=DT), torch.ones(3, dtype=DT)),
            3,
            torch.zeros(3, dtype=DT),
            torch.eye(3, dtype=DT),
        )
    with pytest.raises(ValueError, match="cost: expected state_dim 2, got 3"):
        PILCO(
            model,
            LinearController(2, 1),
            QuadraticCost(torch.zeros(3, dtype=DT), torch.ones(3, dtype=DT)),
            3,
            m0,
            S0,
        )
    with pytest.raises(ValueError, match="horizon"):
        PILCO(model, LinearController(2, 1), cost, 0, m0, S0)
    for gamma in (0.0, 1.5):
        with pytest.raises(ValueError, match="discount"):
            PILCO(model, LinearController(2, 1), cost, 3, m0, S0, discount=gamma)


def test_initial_state_is_validated(make_mgpr):
    model = make_mgpr(n=10, E=3, D=2)
    ctrl = LinearController(2, 1)
    cost = QuadraticCost(torch.zeros(2, dtype=DT), torch.ones(2, dtype=DT))
    m0 = torch.zeros(2, dtype=DT)
    bad_cov = torch.tensor([[1.0, 0.0], [0.0, -0.1]], dtype=DT)
    with pytest.raises(
        ValueError, match=r"initial_cov: covariance of shape \(2, 2\) is not positive semi-definite"
    ):
        PILCO(model, ctrl, cost, 3, m0, bad_cov)
    with pytest.raises(
        ValueError, match=r"initial_mean: expected shape \(\.\.\., 2\) .*got \(3,\)"
    ):
        PILCO(model, ctrl, cost, 3, torch.zeros(3, dtype=DT), torch.eye(2, dtype=DT))
    with pytest.raises(ValueError, match="initial_mean: expected finite values"):
        PILCO(model, ctrl, cost, 3, torch.tensor([math.nan, 0.0], dtype=DT), torch.eye(2, dtype=DT))
    pilco = PILCO(model, ctrl, cost, 3, m0, torch.eye(2, dtype=DT))
    with pytest.raises(ValueError, match=r"initial_cov: .*not symmetric"):
        pilco.set_initial_state(m0, torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=DT))
    with pytest.raises(ValueError, match="maxiter, restarts"):
        pilco.optimize_policy(maxiter=0)


def test_non_finite_controller_parameters_raise_numerical_error_not_linalg_error() -> None:
    """A line-search trial point may push the RBF parameters to inf/NaN: the objective must
    report it as NumericalError (which policy search handles), never a raw LinAlgError."""
    from safe_pilco import MGPR, PILCO, NumericalError, RBFController, SaturatingCost

    gen = torch.Generator().manual_seed(0)
    X = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    model = MGPR(X, 0.1 * X[:, :2])
    controller = RBFController(2, 1, 5, max_action=1.0, generator=gen)
    cost = SaturatingCost(torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64))
    pilco = PILCO(model, controller, cost, 3, torch.zeros(2), 0.01 * torch.eye(2))
    with torch.no_grad():
        controller.log_lengthscales.fill_(float("inf"))
    with pytest.raises(NumericalError):
        pilco.expected_cost()
    assert pilco._objective_or_none() is None


# --------------------------------------------------------------- a batch of controllers
def _one_of(batch, r):
    """Controller ``r`` of a batch (unbatched shapes)."""
    names = {name for name, _ in batch.named_parameters()}
    return {k: (v[r] if k in names else v).detach().clone() for k, v in batch.state_dict().items()}


def _looped_costs(pilco, batch):
    out = []
    single = pilco.controller
    for r in range(batch.batch_size):
        c = copy.deepcopy(single)
        c.load_state_dict(_one_of(batch, r))
        pilco.controller = c
        out.append(pilco.expected_cost())
    pilco.controller = single
    return torch.stack(out)


@pytest.mark.parametrize("family", ["linear", "rbf"])
def test_batched_controllers_match_the_loop_in_value_and_gradient(make_mgpr, family):
    """A batch of controllers (the fused kernel's leading controller dimension) propagates as
    its controllers one by one."""
    gen = torch.Generator().manual_seed(3)
    ctrl = (
        LinearController(2, 1, 1.5, generator=gen)
        if family == "linear"
        else RBFController(2, 1, 6, 1.5, generator=gen)
    )
    # two initial distributions: the batch of controllers sees both
    pilco = _pilco(
        make_mgpr,
        ctrl,
        horizon=3,
        m0=torch.tensor([[0.3, -0.2], [-0.1, 0.4]], dtype=DT),
    )
    batch = ctrl.batched(3, torch.Generator().manual_seed(9))
    assert batch.batch_size == 3 and ctrl.batch_size is None
    pilco.controller = batch
    value = pilco.expected_cost()
    pilco.controller = ctrl
    assert value.shape == (3, 2)
    looped = _looped_costs(pilco, batch)
    torch.testing.assert_close(value, looped, rtol=1e-12, atol=1e-12)
    # the gradient of the sum holds each controller's own gradient
    weights = torch.tensor([[1.0, 2.0], [0.5, -1.0], [3.0, 0.25]], dtype=DT)
    grads = torch.autograd.grad((value * weights).sum(), list(batch.parameters()))
    for r in range(3):
        c = copy.deepcopy(ctrl)
        c.load_state_dict(_one_of(batch, r))
        pilco.controller = c
        own = torch.autograd.grad((pilco.expected_cost() * weights[r]).sum(), list(c.parameters()))
        for g_batch, g_own in zip(grads, own, strict=True):
            torch.testing.assert_close(g_batch[r], g_own, rtol=1e-10, atol=1e-12)
    pilco.controller = ctrl
    # controller 0 of the batch is the controller itself; batched actions match the loop too
    for name, p in ctrl.named_parameters():
        torch.testing.assert_close(dict(batch.named_parameters())[name][0], p)
    x = torch.randn(3, 5, 2, generator=gen, dtype=DT)
    for r in range(3):
        c = copy.deepcopy(ctrl)
        c.load_state_dict(_one_of(batch, r))
        torch.testing.assert_close(batch(x)[r], c(x[r]), rtol=1e-12, atol=1e-12)


def test_batched_api_errors():
    ctrl = LinearController(2, 1)
    with pytest.raises(ValueError, match="count: expected an integer >= 1"):
        ctrl.batched(0)
    batch = ctrl.batched(2)
    with pytest.raises(ValueError, match="already a batch"):
        batch.batched(2)
    with pytest.raises(ValueError, match=r"x: a batch of 2 controllers"):
        batch(torch.zeros(3, 2, dtype=DT))


# ----------------------------------------------------------------------- policy restarts
def test_restarts_start_from_the_current_parameters_then_from_randomize(monkeypatch):
    """Restart 0 starts from the controller's parameters, restart r > 0 from the r-th draw of
    ``randomize`` from ``seed``; each restart is one L-BFGS run (``minimize_lbfgs``)."""
    import safe_pilco.pilco as pilco_module

    pilco = _toy_linear_system()
    expected = [pilco.controller.weight.detach().clone()]
    draws = copy.deepcopy(pilco.controller)
    gen = torch.Generator().manual_seed(4)
    for _ in range(2):
        draws.randomize(gen)
        expected.append(draws.weight.detach().clone())
    starts, runs = [], []
    real = pilco_module.minimize_lbfgs

    def spy(start, evaluate, **options):
        starts.append([t.clone() for t in start])
        runs.append(real(start, evaluate, **options))
        return runs[-1]

    monkeypatch.setattr(pilco_module, "minimize_lbfgs", spy)
    result = pilco.optimize_policy(maxiter=3, restarts=3, seed=4)
    names = [name for name, _ in pilco.controller.named_parameters()]
    for start, weight in zip(starts, expected, strict=True):
        assert torch.equal(start[names.index("weight")], weight)
    assert result.evaluations == sum(run.evaluations for run in runs)
    assert result.restart_costs == [run.value for run in runs]


def test_a_restart_that_cannot_be_evaluated_backs_off_and_the_others_run():
    """The objective cannot be evaluated beyond the weight -1.5 (on the way to the deadbeat gain
    -2): each restart that gets there backs off, is reported, and keeps a finite policy."""
    from safe_pilco import NumericalError

    pilco = _toy_linear_system()

    def objective():
        if bool((pilco.controller.weight < -1.5).any()):
            raise NumericalError("test: weight below -1.5")
        return pilco.expected_cost()

    result = pilco.optimize_policy(maxiter=15, restarts=3, seed=1, objective=objective)
    assert float(pilco.controller.weight.detach()) >= -1.5
    assert len(result.messages) >= 2
    assert "the objective became NaN/inf (rolled back" in result.messages[0]
    assert all(math.isfinite(c) for c in result.restart_costs)
    assert result.expected_cost == min(result.restart_costs)
    assert "evaluations" in str(result) and "batched" not in str(result)


def test_float32_opt_in_matches_float64(make_mgpr):
    """The documented float32 accuracy (README): measured 1.8e-4 relative error in the expected
    cost and 1.0e-2 in the gradient (the RBF policy's (K + 1e-4 I)⁻¹ is ill-conditioned);
    asserted with some margin."""
    results = {}
    for dtype in (torch.float64, torch.float32):
        model = make_mgpr(n=40, E=3, D=2, seed=2)
        X, Y = model.X.to(dtype), model.Y.to(dtype)
        m32 = MGPR(
            X,
            Y,
            model.lengthscales.detach().to(dtype),
            model.signal_variance.detach().to(dtype),
            model.noise_variance.detach().to(dtype),
            noise_floor=model.noise_floor,
        )
        # the same parameters in both precisions (random draws differ between dtypes)
        ctrl = RBFController(2, 1, 8, 1.5, generator=torch.Generator().manual_seed(1)).to(dtype)
        cost = SaturatingCost(torch.zeros(2, dtype=dtype), torch.tensor([1.0, 2.0], dtype=dtype))
        m0 = torch.tensor([0.3, -0.2], dtype=dtype)
        pilco = PILCO(m32, ctrl, cost, 10, m0, 0.05 * torch.eye(2, dtype=dtype))
        value = pilco.expected_cost()
        assert value.dtype == dtype
        grad = torch.autograd.grad(value, list(ctrl.parameters()))
        results[dtype] = (value.double(), torch.cat([g.double().flatten() for g in grad]))
    v64, g64 = (t.detach() for t in results[torch.float64])
    v32, g32 = (t.detach() for t in results[torch.float32])
    assert abs(float(v32 - v64)) <= 1e-3 * abs(float(v64))
    assert float((g32 - g64).norm()) <= 3e-2 * float(g64.norm())


# ---------------------------------------------------------------------- numerical guards
def test_psd_guard_is_a_no_op_on_positive_definite_input(random_spd):
    from safe_pilco.pilco import psd_guard

    gen = torch.Generator().manual_seed(3)
    S = torch.stack([random_spd(3, gen) for _ in range(4)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torch.testing.assert_close(psd_guard(S), S, rtol=0, atol=1e-15)


def test_psd_guard_clips_negative_eigenvalues_with_a_warning_and_keeps_the_gradient():
    from safe_pilco.pilco import psd_guard

    gen = torch.Generator().manual_seed(4)
    Q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=DT))
    eig = torch.tensor([-1e-7, 0.5, 2.0], dtype=DT)
    S = (Q * eig) @ Q.T
    S = S + torch.tensor([[0, 1e-14, 0], [0, 0, 0], [0, 0, 0]], dtype=DT)  # slightly asymmetric
    S.requires_grad_(True)
    with pytest.warns(
        RuntimeWarning, match=r"clipped negative eigenvalues .*the largest 1e-07 = 5e-08 x"
    ):
        out = psd_guard(S)
    torch.testing.assert_close(out, out.T, rtol=0, atol=0)
    # independent oracle: the nearest PSD matrix keeps the eigenvectors and clips λ to 0
    expected = (Q * eig.clamp_min(0.0)) @ Q.T
    torch.testing.assert_close(out.detach(), expected, rtol=0, atol=1e-14)
    assert float(torch.linalg.eigvalsh(out.detach()).min()) >= -1e-15
    W = torch.randn(3, 3, generator=gen, dtype=DT)
    (grad,) = torch.autograd.grad((out * W).sum(), S)
    torch.testing.assert_close(grad, 0.5 * (W + W.T), rtol=0, atol=1e-15)


def test_psd_guard_refuses_an_indefinite_matrix_beyond_round_off():
    from safe_pilco import NumericalError
    from safe_pilco.pilco import psd_guard

    S = torch.diag(torch.tensor([-1e-3, 0.5, 2.0], dtype=DT))
    with pytest.raises(NumericalError, match=r"not positive semi-definite beyond round-off"):
        psd_guard(S)


def test_psd_guard_clips_round_off_of_a_singular_covariance_silently():
    from safe_pilco.pilco import psd_guard

    v = torch.tensor([[1.0], [1e-3], [2.0]], dtype=DT)
    S = v @ v.T  # rank 1: the eigenvalue 0 comes out as about ±1e-16
    S[0, 2] += 1e-16
    S[2, 0] += 1e-16
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = psd_guard(S)
    assert float(torch.linalg.eigvalsh(out).min()) >= -1e-15 * float(out.abs().max())
    torch.testing.assert_close(out, 0.5 * (S + S.T), rtol=0, atol=1e-15)


def test_propagation_with_an_indefinite_step_covariance_raises(make_mgpr, monkeypatch):
    """Inject damage far beyond round-off into the model's output covariance: the propagation
    must raise NumericalError (which the policy search rolls back), never return it."""
    import safe_pilco.pilco as pilco_module
    from safe_pilco import NumericalError

    real = pilco_module.se_moment_match_factor

    def damaged(mean, cov, terms):
        m, s, c = real(mean, cov, terms)
        return m, s - 0.7 * torch.eye(s.shape[-1], dtype=s.dtype), c

    pilco = _pilco(make_mgpr, horizon=3)
    monkeypatch.setattr(pilco_module, "se_moment_match_factor", damaged)
    with pytest.raises(NumericalError, match="propagated state covariance: not positive semi"):
        pilco.propagate()
    assert pilco._objective_or_none() is None


# ------------------------------------------------------------- NaN in the policy search
class _NaNGradient(torch.autograd.Function):
    """Identity forward; NaN backward while ``armed`` (injects a NaN gradient)."""

    armed = False

    @staticmethod
    def forward(ctx, x):  # type: ignore[override]
        return x.clone()

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        return torch.full_like(grad, math.nan) if _NaNGradient.armed else grad


@pytest.mark.parametrize("fault", ["objective", "gradient"])
def test_policy_search_rolls_back_an_injected_nan(fault: str) -> None:
    """After 3 evaluations the objective (or its gradient) is NaN at every new point: the search
    must keep the last finite parameters, report the problem and return a finite policy."""
    pilco = _toy_linear_system()
    calls = 0
    seen: list[torch.Tensor] = []

    def objective() -> torch.Tensor:
        nonlocal calls
        calls += 1
        value = pilco.expected_cost().mean()
        w = pilco.controller.weight
        if calls > 3 and not any(torch.equal(w.detach(), s) for s in seen[:3]):
            if fault == "objective":
                return value * math.nan
            _NaNGradient.armed = True
            return value + 0.0 * _NaNGradient.apply(w).sum()
        _NaNGradient.armed = False
        seen.append(w.detach().clone())
        return value

    result = pilco.optimize_policy(maxiter=10, restarts=1, objective=objective)
    _NaNGradient.armed = False
    word = "objective" if fault == "objective" else "gradient"
    assert result.messages and f"the {word} became NaN/inf" in result.messages[0]
    assert "rolled back" in result.messages[0]
    assert all(bool(p.isfinite().all()) for p in pilco.controller.parameters())
    assert math.isfinite(result.expected_cost)
    # the returned parameters are one of the finite points the search evaluated
    assert any(torch.equal(pilco.controller.weight.detach(), s) for s in seen)


def test_policy_search_that_never_sees_a_finite_objective_raises() -> None:
    from safe_pilco import NumericalError

    pilco = _toy_linear_system()
    with pytest.raises(NumericalError, match="every restart failed"):
        pilco.optimize_policy(
            maxiter=3, restarts=2, objective=lambda: pilco.expected_cost().mean() * math.nan
        )


def test_policy_search_never_returns_non_finite_parameters() -> None:
    """A NaN parameter that the objective does not see must not slip through."""
    from safe_pilco import NumericalError

    pilco = _toy_linear_system()
    with torch.no_grad():
        pilco.controller.bias.fill_(math.nan)
    w = pilco.controller.weight
    with pytest.raises(NumericalError, match=r"non-finite controller parameters \['bias'\]"):
        pilco.optimize_policy(maxiter=3, restarts=1, objective=lambda: (w + 2.0).square().sum())
