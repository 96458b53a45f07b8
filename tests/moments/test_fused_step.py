"""Tests of the fused whole-operation paths against the composed pure-torch reference.

* :class:`safe_pilco.moments.se._SEMoments` (the whole of ``se_moment_match_factor`` in C++, with a
  hand-derived backward);
* :func:`safe_pilco.moments.fused_step.fused_propagate_step` and
  :func:`~safe_pilco.moments.fused_step.fused_rollout` (a whole PILCO step / rollout, on the
  state itself or through sine/cosine state features).

The reference is the composed torch path with autograd (``settings.kernel("torch")``); values and
gradients must agree to rounding (float64) and ``gradcheck`` must pass on the fused operations
alone. Skipped, with the reason, only where the kernel cannot be built.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

import pytest
import torch

import safe_pilco.moments.fused_step as fused_step
from safe_pilco import (
    MGPR,
    PILCO,
    NumericalError,
    RBFController,
    SaturatingCost,
    propagate_step,
    settings,
)
from safe_pilco.moments.se import SETerms, se_moment_match_factor
from safe_pilco.policy.features import StateFeatures

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module", autouse=True)
def kernel(fused_kernel):
    """The compiled kernel (see the ``fused_kernel`` fixture of conftest.py)."""
    return fused_kernel


def _mode(mode: str) -> AbstractContextManager[str]:
    """``torch``: no C++ (the reference); ``fused``: the fused operation of whatever is called
    (the whole SE moment matching for ``se_moment_match_factor``, the whole step or rollout for
    ``propagate_step`` and ``PILCO.propagate``), required (``KernelUnavailable`` otherwise)."""
    assert mode in ("torch", "fused"), mode
    return settings.kernel(mode)


@contextmanager
def _counting_rollouts() -> Iterator[dict[str, int]]:
    """Count the calls of the fused rollout operation inside the block (``counts["n"]``)."""
    counts = {"n": 0}
    real = fused_step._PilcoRollout.apply

    def counted(*args):
        counts["n"] += 1
        return real(*args)

    fused_step._PilcoRollout.apply = counted
    try:
        yield counts
    finally:
        fused_step._PilcoRollout.apply = real


def _close(got: torch.Tensor, want: torch.Tensor, name: str, rtol: float = 1e-11) -> None:
    scale = max(1e-300, float(want.detach().abs().max())) if want.numel() else 1.0
    torch.testing.assert_close(
        got, want, rtol=rtol, atol=rtol * scale, msg=lambda m: f"{name}: {m}"
    )


def _se_inputs(n, E, D, term_lead=(), lead=(), latent=True, seed=0, dtype=DT):
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(*term_lead, n, E, generator=gen, dtype=dtype)
    inv_ell = 0.5 + torch.rand(*term_lead, D, E, generator=gen, dtype=dtype)
    log_sf2 = 0.3 * torch.randn(*term_lead, D, generator=gen, dtype=dtype)
    beta = torch.randn(*term_lead, D, n, generator=gen, dtype=dtype)
    inv_k = None
    if latent:
        A = torch.randn(D, n, n, generator=gen, dtype=dtype)
        inv_k = A @ A.transpose(-1, -2) / n
    mean = 0.5 * torch.randn(*lead, E, generator=gen, dtype=dtype)
    B = torch.randn(*lead, E, E, generator=gen, dtype=dtype)
    cov = 0.3 * B @ B.transpose(-1, -2) / E + 0.01 * torch.eye(E, dtype=dtype)
    return [X, inv_ell, log_sf2, beta], inv_k, mean, cov


# (n, E, D, terms' batch dims, inputs' batch dims, latent variance)
SE_CASES = [
    (7, 3, 2, (), (), True),
    (9, 5, 4, (), (3,), True),
    (6, 4, 1, (), (), False),
    (8, 4, 2, (3,), (3,), False),
    (5, 3, 3, (2, 1), (2, 4), False),
    (130, 5, 4, (), (2,), True),  # several column chunks of the (n, n) pass
]


@pytest.mark.parametrize("case", SE_CASES, ids=[f"n{c[0]}-E{c[1]}-D{c[2]}" for c in SE_CASES])
def test_se_moments_match_the_composed_torch_path(case):
    n, E, D, term_lead, lead, latent = case
    terms, inv_k, mean, cov = _se_inputs(n, E, D, term_lead, lead, latent)
    leaves = [t.clone().requires_grad_() for t in (mean, cov, *terms)]

    def run(mode: str) -> list[torch.Tensor]:
        m, S, *tt = leaves
        with _mode(mode):
            outs = se_moment_match_factor(m, S, SETerms(*tt, inv_k))
        gen = torch.Generator().manual_seed(1)
        loss = sum((o * torch.randn(o.shape, generator=gen, dtype=DT)).sum() for o in outs)
        return [o.detach() for o in outs] + list(torch.autograd.grad(loss, leaves))

    names = [
        "mean_f",
        "cov_f",
        "factor",
        "d mean",
        "d cov",
        "d X",
        "d inv_ell",
        "d log_sf2",
        "d beta",
    ]
    for name, got, want in zip(names, run("fused"), run("torch"), strict=True):
        _close(got, want, name)


@pytest.mark.parametrize("threads", [2, 3])
def test_se_moments_with_threads_match_the_composed_torch_path(threads):
    """A GP without gradients for its own terms (the policy-search case): the backward pass splits
    the output pairs between threads, and the (n, n) pass its rows."""
    terms, inv_k, mean, cov = _se_inputs(260, 5, 4, (), (), True, seed=7)
    leaves = [mean.clone().requires_grad_(), cov.clone().requires_grad_()]

    def run(mode: str) -> list[torch.Tensor]:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            with _mode(mode):
                outs = se_moment_match_factor(*leaves, SETerms(*terms, inv_k))
        finally:
            torch.set_num_threads(before)
        gen = torch.Generator().manual_seed(1)
        loss = sum((o * torch.randn(o.shape, generator=gen, dtype=DT)).sum() for o in outs)
        torch.set_num_threads(threads)
        try:
            grads = torch.autograd.grad(loss, leaves)
        finally:
            torch.set_num_threads(before)
        return [o.detach() for o in outs] + list(grads)

    for name, got, want in zip(
        ["mean_f", "cov_f", "factor", "d mean", "d cov"], run("fused"), run("torch"), strict=True
    ):
        _close(got, want, name)


def test_se_moments_gradcheck():
    terms, inv_k, mean, cov = _se_inputs(6, 3, 2, (), (2,), True, seed=3)

    def fn(m, S, X, inv_ell, log_sf2, beta):
        S = 0.5 * (S + S.transpose(-1, -2))  # the operation reads a symmetric covariance
        with _mode("fused"):
            return se_moment_match_factor(m, S, SETerms(X, inv_ell, log_sf2, beta, inv_k))

    inputs = [t.clone().requires_grad_() for t in (mean, cov, *terms)]
    assert torch.autograd.gradcheck(fn, inputs)


def test_se_moments_float32_matches_float64():
    terms, inv_k, mean, cov = _se_inputs(40, 5, 4, (), (2,), True, seed=4)
    with _mode("fused"):
        want = se_moment_match_factor(mean, cov, SETerms(*terms, inv_k))
        f32 = [t.float() for t in terms]
        got = se_moment_match_factor(mean.float(), cov.float(), SETerms(*f32, inv_k.float()))
    for name, g, w in zip(["mean_f", "cov_f", "factor"], got, want, strict=True):
        assert g.dtype == torch.float32
        _close(g.double(), w, name, rtol=1e-4)


def test_se_moments_non_positive_definite_input_raises_linalg_error():
    terms, inv_k, mean, cov = _se_inputs(6, 3, 2)
    bad = cov - 5.0 * torch.eye(3, dtype=DT)  # B = Λ^-½ S Λ^-½ + I is then indefinite
    with _mode("fused"), pytest.raises(torch.linalg.LinAlgError, match="cholesky failed"):
        se_moment_match_factor(mean, bad, SETerms(*terms, inv_k))


def test_se_moments_falls_back_where_it_does_not_apply():
    """A differentiable inv_k is not supported by the fused operation: the composed path runs
    (and refuses it, as it always did)."""
    terms, inv_k, mean, cov = _se_inputs(6, 3, 2)
    with _mode("fused"), pytest.raises(ValueError, match="M: exp_bilinear_sum treats M"):
        se_moment_match_factor(mean, cov, SETerms(*terms, inv_k.requires_grad_()))


# ------------------------------------------------------------------------ whole step / rollout
def _problem(n=25, squash="sin", max_action=1.0, restarts=None, init_lead=(), horizon=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    D, F = 3, 1
    X = torch.randn(n, D + F, generator=gen, dtype=DT)
    Y = 0.2 * torch.sin(X[:, :D] + X[:, D:]) + 0.01 * torch.randn(n, D, generator=gen, dtype=DT)
    model = MGPR(
        X,
        Y,
        lengthscales=torch.full((D + F,), 1.2),
        signal_variance=torch.full((D,), 0.05),
        noise_variance=torch.full((D,), 1e-3),
    )
    ctrl = RBFController(D, F, 12, max_action=max_action, squash=squash, generator=gen)
    if restarts:
        ctrl = ctrl.batched(restarts, generator=gen)
    m0 = 0.1 * torch.randn(*init_lead, D, generator=gen, dtype=DT)
    cost = SaturatingCost(torch.ones(D, dtype=DT), torch.eye(D, dtype=DT))
    return PILCO(model, ctrl, cost, horizon, m0, 0.05 * torch.eye(D, dtype=DT)), ctrl


STEP_CASES = [
    ("sin", 1.0, None, ()),
    ("sat", 2.0, None, ()),
    ("sin", None, None, ()),  # no saturation
    ("sin", 1.0, 3, ()),  # a batch of 3 controllers
    ("sat", 1.5, None, (2,)),  # 2 initial distributions
    ("sat", 1.0, 2, (3,)),  # both
]


@pytest.mark.parametrize(
    "case", STEP_CASES, ids=[f"{c[0]}-e{c[1]}-R{c[2]}-init{len(c[3])}" for c in STEP_CASES]
)
def test_rollout_matches_the_composed_torch_path(case):
    squash, max_action, restarts, init_lead = case
    pilco, ctrl = _problem(
        squash=squash, max_action=max_action, restarts=restarts, init_lead=init_lead
    )

    def run(mode: str) -> list[torch.Tensor]:
        ctrl.zero_grad()
        with _mode(mode):
            means, covs = pilco.propagate()
            J = pilco.trajectory_cost(means, covs)
        gen = torch.Generator().manual_seed(2)
        loss = J.sum() + (means * torch.randn(means.shape, generator=gen, dtype=DT)).sum()
        loss.backward()
        return [means.detach(), covs.detach()] + [p.grad.clone() for p in ctrl.parameters()]

    with _counting_rollouts() as calls:
        got = run("fused")
    assert calls["n"] == 1
    want = run("torch")
    names = ["means", "covs"] + [f"d {n}" for n, _ in ctrl.named_parameters()]
    for name, g, w in zip(names, got, want, strict=True):
        _close(g, w, name)


def _check_single_step_against_composed(pilco, ctrl, m0, S0) -> None:
    """propagate_step's fused path against the composed torch path, with gradients for the
    initial distribution, the controller and the GP's own terms (all inputs of the operation)."""
    g = pilco.model.posterior_terms()
    model_leaves = [
        t.detach().clone().requires_grad_()
        for t in (g.inputs, g.inv_lengthscales, g.log_signal_variance, g.beta)
    ]
    leaves = [m0, S0, *ctrl.parameters(), *model_leaves]

    def run(mode: str) -> list[torch.Tensor]:
        with _mode(mode), _counting_rollouts() as calls:
            terms = SETerms(*model_leaves, g.inv_k)
            m1, S1 = propagate_step(m0, S0, ctrl.moment_matcher(), terms, pilco.features)
        assert calls["n"] == (1 if mode == "fused" else 0)
        gen = torch.Generator().manual_seed(3)
        loss = sum((o * torch.randn(o.shape, generator=gen, dtype=DT)).sum() for o in (m1, S1))
        return [m1.detach(), S1.detach(), *torch.autograd.grad(loss, leaves)]

    for i, (got, want) in enumerate(zip(run("fused"), run("torch"), strict=True)):
        _close(got, want, f"output {i}")


def _rollout_gradcheck(pilco, ctrl, horizon: int) -> None:
    """gradcheck of the fused rollout alone in the initial distribution and the controller's
    terms (the squashing is ``sat``)."""
    terms = ctrl._terms()
    g = pilco.model.posterior_terms()
    ctrl_leaves = [
        t.detach().clone().requires_grad_()
        for t in (terms.inputs, terms.inv_lengthscales, terms.log_signal_variance, terms.beta)
    ]

    def fn(m, S, cX, cil, clsf, cbeta):
        S = 0.5 * (S + S.transpose(-1, -2))
        out = fused_step.fused_rollout(
            m,
            S,
            SETerms(cX, cil, clsf, cbeta, None),
            ctrl.max_action,
            "sat",
            g,
            horizon,
            pilco.features,
        )
        assert out is not None
        return out[0], out[1]

    m0 = pilco.initial_mean.clone().requires_grad_()
    S0 = pilco.initial_cov.clone().requires_grad_()
    assert torch.autograd.gradcheck(fn, [m0, S0, *ctrl_leaves])


def test_single_fused_step_matches_composed_step_including_model_gradients():
    pilco, ctrl = _problem(squash="sat", max_action=1.5, n=15)
    m0 = torch.tensor([0.1, -0.2, 0.05], dtype=DT, requires_grad=True)
    S0 = (0.04 * torch.eye(3, dtype=DT) + 0.01).requires_grad_()
    _check_single_step_against_composed(pilco, ctrl, m0, S0)


def test_rollout_gradcheck():
    pilco, ctrl = _problem(n=8, squash="sat", max_action=1.0, horizon=3, seed=5)
    _rollout_gradcheck(pilco, ctrl, 3)


def test_rollout_backward_twice_with_a_retained_graph_gives_the_same_gradient():
    pilco, ctrl = _problem()
    J = pilco.expected_cost()
    first = torch.autograd.grad(J, list(ctrl.parameters()), retain_graph=True)
    second = torch.autograd.grad(J, list(ctrl.parameters()))
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)


def test_interleaved_rollouts_keep_their_own_tensors():
    """The fused rollout reuses the tensors of an earlier rollout once nothing references them
    (``TensorPool`` in ``_scratch.h``). Rollouts whose graphs, retained graphs or gradients are
    still held must keep theirs: each result here equals the same computation run alone."""
    pilco_a, ctrl_a = _problem(seed=0)
    pilco_b, ctrl_b = _problem(seed=1)
    params_a, params_b = list(ctrl_a.parameters()), list(ctrl_b.parameters())

    def alone(pilco, params):
        J = pilco.expected_cost()
        return J.detach().clone(), [g.clone() for g in torch.autograd.grad(J, params)]

    want_a, want_b = alone(pilco_a, params_a), alone(pilco_b, params_b)
    with _counting_rollouts() as calls:
        J_a = pilco_a.expected_cost()  # A's graph stays alive throughout
        J_b = pilco_b.expected_cost()
        grads_b = torch.autograd.grad(J_b, params_b)
        grads_a = torch.autograd.grad(J_a, params_a, retain_graph=True)
        J_b2 = pilco_b.expected_cost()  # while A's retained graph and both gradients are held
        grads_b2 = torch.autograd.grad(J_b2, params_b)
        grads_a2 = torch.autograd.grad(J_a, params_a)
    assert calls["n"] == 3
    assert torch.equal(J_a.detach(), want_a[0])
    assert torch.equal(J_b.detach(), want_b[0]) and torch.equal(J_b2.detach(), want_b[0])
    for grads, want in (
        (grads_a, want_a[1]),
        (grads_a2, want_a[1]),
        (grads_b, want_b[1]),
        (grads_b2, want_b[1]),
    ):
        for g, w in zip(grads, want, strict=True):
            assert torch.equal(g, w)


def test_released_pools_are_reallocated_with_the_same_results(kernel):
    """``fused.release_pools()`` frees what the rollout keeps between calls on this thread; the
    next rollout allocates afresh and gives the same value and gradient."""
    from safe_pilco.moments import fused

    pilco, ctrl = _problem(seed=2)
    params = list(ctrl.parameters())

    def run():
        J = pilco.expected_cost()
        return J.detach().clone(), [g.clone() for g in torch.autograd.grad(J, params)]

    fused.release_pools()  # earlier rollouts on this thread may have left larger pools
    with _counting_rollouts() as calls:
        want = run()
        held = fused.pool_bytes()
        assert held > 0
        assert fused.release_pools() == held
        assert fused.pool_bytes() == 0 and fused.release_pools() == 0
        got = run()
    assert calls["n"] == 2
    assert torch.equal(got[0], want[0])
    for g, w in zip(got[1], want[1], strict=True):
        assert torch.equal(g, w)
    assert fused.pool_bytes() == held  # the same tensors again


def test_rollout_float32_close_to_float64():
    pilco, ctrl = _problem(n=30)
    want = pilco.expected_cost().detach()
    model32 = MGPR(
        pilco.model.X.float(),
        pilco.model.Y.float(),
        lengthscales=torch.full((4,), 1.2),
        signal_variance=torch.full((3,), 0.05),
        noise_variance=torch.full((3,), 1e-3),
    )
    ctrl32 = RBFController(3, 1, 12, max_action=1.0, dtype=torch.float32)
    ctrl32.load_state_dict({k: v.float() for k, v in ctrl.state_dict().items()})
    pilco32 = PILCO(
        model32,
        ctrl32,
        pilco.cost,
        pilco.horizon,
        pilco.initial_mean.float(),
        pilco.initial_cov.float(),
    )
    with _counting_rollouts() as calls:
        got = pilco32.expected_cost()
    assert calls["n"] == 1 and got.dtype == torch.float32
    _close(got.double(), want, "expected cost", rtol=1e-4)


def test_rollout_falls_back_to_the_guarded_per_step_path_when_a_step_needs_psd_guard(
    monkeypatch,
):
    """A step whose covariance has no Cholesky factor is redone by the per-step path (which
    applies psd_guard); the result is the per-step path's."""
    pilco, _ = _problem()
    with _mode("torch"):
        want = pilco.propagate()
    real = fused_step.controller_rollout

    def flagged(*args, **kwargs):
        means, covs, bad = real(*args, **kwargs)
        return means, covs, torch.ones_like(bad)

    monkeypatch.setattr("safe_pilco.pilco.controller_rollout", flagged)
    got = pilco.propagate()
    for g, w in zip(got, want, strict=True):
        _close(g, w, "per-step result")


def test_rollout_cholesky_failure_names_the_step():
    """NaN controller targets make the first joint state-action covariance NaN: the model's
    Cholesky fails inside the fused rollout, reported as NumericalError naming the step."""
    pilco, ctrl = _problem()
    with torch.no_grad():
        ctrl.targets.fill_(float("nan"))
    with pytest.raises(NumericalError, match=r"step 1 failed: .*cholesky failed"):
        pilco.propagate()


def test_linear_controllers_keep_the_composed_path():
    """The fused rollout only takes the RBF network."""
    from safe_pilco import LinearController

    pilco, _ = _problem()
    pilco.controller = LinearController(3, 1, max_action=1.0)
    with _counting_rollouts() as calls:
        pilco.expected_cost()
    assert calls["n"] == 0


# ----------------------------------------------------------------- rollout through state features
def _feature_problem(
    angles=(3,),
    policy_dims=None,
    model_dims=None,
    restarts=None,
    init_lead=(),
    squash="sat",
    n=20,
    horizon=5,
    seed=0,
):
    """A 4-dim state whose controller and GP read ``φ = [x, sin θ, cos θ]`` (default dims: the
    non-angles and the sines and cosines, as PILCO's cart-pole), with a correlated initial
    covariance so that every cross term of the features' moments is non-zero."""
    gen = torch.Generator().manual_seed(seed)
    D, F = 4, 1
    features = StateFeatures(D, angles, policy_dims, model_dims)
    n_pol, n_mod = len(features.policy_dims), len(features.model_dims)
    X = torch.randn(n, n_mod + F, generator=gen, dtype=DT)
    Y = 0.2 * torch.sin(X[:, :1] + X[:, -1:] + torch.arange(D, dtype=DT)) + 0.01 * torch.randn(
        n, D, generator=gen, dtype=DT
    )
    model = MGPR(
        X,
        Y,
        lengthscales=torch.full((n_mod + F,), 1.2),
        signal_variance=torch.full((D,), 0.05),
        noise_variance=torch.full((D,), 1e-3),
    )
    ctrl = RBFController(n_pol, F, 10, max_action=1.5, squash=squash, generator=gen)
    if restarts:
        ctrl = ctrl.batched(restarts, generator=gen)
    m0 = 0.4 * torch.randn(*init_lead, D, generator=gen, dtype=DT)
    A = torch.randn(D, D, generator=gen, dtype=DT)
    S0 = 0.05 * torch.eye(D, dtype=DT) + 0.02 * A @ A.T
    cost = SaturatingCost(torch.ones(D, dtype=DT), torch.eye(D, dtype=DT))
    return PILCO(model, ctrl, cost, horizon, m0, S0, features=features), ctrl


FEATURE_CASES = {
    "one-angle": {},  # cart-pole's features: [x, ẋ, θ̇, sin θ, cos θ]
    "two-angles": {"angles": (1, 3)},
    "angles-and-raw-angle": {  # the controller also reads a raw angle; the GP a subset
        "angles": (1, 3),
        "policy_dims": (0, 1, 2, 3, 4, 5, 7),
        "model_dims": (0, 2, 4, 5, 6, 7),
    },
    "three-angles-sin": {"angles": (0, 2, 3), "squash": "sin"},
    "no-angles-subsets": {"angles": (), "policy_dims": (0, 2, 3), "model_dims": (1, 2, 3)},
    "batch": {"angles": (1, 3), "restarts": 3, "init_lead": (2,)},
    # wide inputs (the compile-time loops' largest sizes): GP inputs E = 9, controller 8 ...
    "four-angles": {"angles": (0, 1, 2, 3)},
    # ... and both E = 10 (raw angles read too)
    "four-angles-wide": {
        "angles": (0, 1, 2, 3),
        "policy_dims": tuple(range(10)),
        "model_dims": tuple(range(9)),
    },
}


@pytest.mark.parametrize("case", list(FEATURE_CASES), ids=list(FEATURE_CASES))
def test_rollout_through_state_features_matches_the_composed_torch_path(case):
    """Values and gradients (initial distribution and controller) of a rollout whose controller
    and GP read sine/cosine features: the fused operation against autograd through the composed
    torch path (trig.py's moments, the torch SE moment matching)."""
    pilco, ctrl = _feature_problem(**FEATURE_CASES[case])
    m0, S0 = pilco.initial_mean.clone(), pilco.initial_cov.clone()

    def run(mode: str) -> list[torch.Tensor]:
        ctrl.zero_grad()
        mean0, cov0 = m0.clone().requires_grad_(), S0.clone().requires_grad_()
        pilco.initial_mean, pilco.initial_cov = mean0, cov0
        with _mode(mode):
            means, covs = pilco.propagate()
            J = pilco.trajectory_cost(means, covs)
        gen = torch.Generator().manual_seed(2)
        loss = (
            J.sum()
            + (means * torch.randn(means.shape, generator=gen, dtype=DT)).sum()
            + (covs * torch.randn(covs.shape, generator=gen, dtype=DT)).sum()
        )
        loss.backward()
        grads = [mean0.grad, cov0.grad] + [p.grad.clone() for p in ctrl.parameters()]
        return [means.detach(), covs.detach(), *grads]

    with _counting_rollouts() as calls:
        got = run("fused")
    assert calls["n"] == 1
    want = run("torch")
    names = ["means", "covs", "d m0", "d S0"] + [f"d {n}" for n, _ in ctrl.named_parameters()]
    for name, g, w in zip(names, got, want, strict=True):
        _close(g, w, name)


def test_single_fused_step_through_features_matches_composed_step_including_model_gradients():
    pilco, ctrl = _feature_problem(angles=(1, 3), n=12)
    m0 = pilco.initial_mean.clone().requires_grad_()
    S0 = pilco.initial_cov.clone().requires_grad_()
    _check_single_step_against_composed(pilco, ctrl, m0, S0)


def test_rollout_through_features_gradcheck():
    """Finite differences of the fused operation alone (the sine/cosine moments' hand-derived
    backward included): two angles, one of them also read raw by the controller."""
    pilco, ctrl = _feature_problem(
        angles=(1, 3), policy_dims=(0, 2, 3, 4, 5, 6, 7), n=8, horizon=3, seed=5
    )
    _rollout_gradcheck(pilco, ctrl, 3)


def test_rollout_does_not_apply_to_inputs_that_do_not_match_the_features():
    pilco, ctrl = _feature_problem()
    terms = ctrl._terms()
    other = StateFeatures(4, (1, 3))  # 6 policy features; the controller reads 5
    out = fused_step.fused_rollout(
        pilco.initial_mean,
        pilco.initial_cov,
        terms,
        ctrl.max_action,
        "sat",
        pilco.model.posterior_terms(),
        3,
        other,
    )
    assert out is None
