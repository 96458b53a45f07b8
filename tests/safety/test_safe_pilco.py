"""Safe-PILCO: the λ schedule, acceptance and rejection, and that a rejected policy never runs."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import pytest
import torch

from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
from safe_pilco.safety.constraints import HalfspaceConstraint
from safe_pilco.safety.risk import RiskEstimator
from safe_pilco.safety.safe_pilco import SafePILCO
from safe_pilco.safety.sampling import SampledVerifier, clopper_pearson_upper

DT = torch.float64


def small_pilco(seed: int = 0) -> PILCO:
    """A GP of x' = x + 0.5 u on [-2, 2] x [-1, 1], a saturated linear controller, T = 4."""
    gen = torch.Generator().manual_seed(seed)
    x = 4 * torch.rand(60, 1, generator=gen, dtype=DT) - 2
    u = 2 * torch.rand(60, 1, generator=gen, dtype=DT) - 1
    model = MGPR(
        torch.cat([x, u], -1), 0.5 * u + 0.01 * torch.randn(60, 1, generator=gen, dtype=DT)
    )
    model.fit(restarts=1, maxiter=50, seed=seed)
    controller = LinearController(1, 1, max_action=1.0, generator=gen)
    cost = SaturatingCost(torch.tensor([1.5], dtype=DT), torch.tensor([2.0], dtype=DT))
    return PILCO(
        model, controller, cost, 4, torch.zeros(1, dtype=DT), 0.01 * torch.eye(1, dtype=DT)
    )


class Scripted:
    """Replaces optimisation and evaluation by scripted risks (tests the rule only): the i-th
    evaluation returns ``risks[i]``; each optimisation writes its call number into the bias."""

    def __init__(self, safe: SafePILCO, risks: list[float]) -> None:
        self.risks = list(risks)
        self.calls = 0
        self.evaluations = 0
        safe.pilco.optimize_policy = self.optimize  # type: ignore[method-assign]
        safe.evaluate = self.evaluate  # type: ignore[method-assign]
        self.safe = safe

    def optimize(self, *args, **kwargs):
        self.calls += 1
        with torch.no_grad():  # each candidate is distinguishable
            self.safe.pilco.controller.bias.fill_(float(self.calls))

    def evaluate(self) -> tuple[float, list[float], float]:
        self.evaluations += 1
        return self.risks[self.evaluations - 1], [0.0], 1.0


def test_accept_below_quarter_threshold_relaxes_penalty() -> None:
    safe = SafePILCO(small_pilco(), RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 10.0)
    Scripted(safe, [0.01])
    d = safe.optimize_policy()
    assert d.accepted and d.executable and d.source == "accepted" and d.attempts == 1
    assert d.penalty == 10.0 and safe.penalty == pytest.approx(7.5)


def test_accept_above_quarter_threshold_keeps_penalty() -> None:
    safe = SafePILCO(small_pilco(), RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 10.0)
    Scripted(safe, [0.05])
    d = safe.optimize_policy()
    assert d.accepted and safe.penalty == 10.0


def test_rejections_raise_penalty_then_accept() -> None:
    safe = SafePILCO(small_pilco(), RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 10.0)
    script = Scripted(safe, [0.5, 0.2, 0.09])
    d = safe.optimize_policy()
    assert d.accepted and d.attempts == 3 and script.calls == 3
    assert d.candidate_risks == [0.5, 0.2, 0.09]
    assert d.penalty == pytest.approx(10.0 * 1.5**2) and safe.penalty == pytest.approx(22.5)
    assert (
        float(safe.pilco.controller.bias.detach()) == 3.0
    )  # the accepted candidate is in the controller


def test_all_rejected_restores_last_accepted_or_nothing() -> None:
    safe = SafePILCO(
        small_pilco(), RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 1.0, max_attempts=3
    )
    script = Scripted(safe, [0.01])
    assert safe.optimize_policy().accepted  # candidate with bias 1 accepted
    script.risks += [0.9, 0.8, 0.7, 0.05]  # three rejected candidates; the previous one: 0.05
    d = safe.optimize_policy()
    assert not d.accepted and d.executable and d.source == "previous"
    assert float(safe.pilco.controller.bias.detach()) == 1.0
    assert safe.penalty == pytest.approx(0.75 * 1.5**3)
    # No accepted policy at all and no backup: nothing executable, pre-call parameters restored.
    fresh = SafePILCO(
        small_pilco(), RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 1.0, max_attempts=2
    )
    Scripted(fresh, [0.9, 0.9])
    before = float(fresh.pilco.controller.bias.detach())
    d = fresh.optimize_policy()
    assert not d.executable and d.source == "none" and math.isnan(d.risk)
    assert float(fresh.pilco.controller.bias.detach()) == before


def test_previous_policy_unsafe_under_new_model_is_not_kept() -> None:
    safe = SafePILCO(
        small_pilco(), RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 1.0, max_attempts=1
    )
    script = Scripted(safe, [0.01])
    safe.optimize_policy()
    script.risks += [0.9, 0.5]  # new candidate 0.9 rejected; the previous one now at 0.5
    d = safe.optimize_policy()
    assert not d.executable and d.source == "none"


def test_real_optimisation_rejects_an_impossible_constraint() -> None:
    pilco = small_pilco()
    # Safe only when x <= -50: every predicted state violates it with probability ~1.
    safe = SafePILCO(
        pilco, RiskEstimator([HalfspaceConstraint([1.0], -50.0)]), 0.05, 1.0, max_attempts=2
    )
    d = safe.optimize_policy(maxiter=5)
    assert not d.accepted and not d.executable
    assert all(r > 0.05 for r in d.candidate_risks)
    assert safe.penalty == pytest.approx(1.5**2)


def test_penalty_makes_the_policy_safer() -> None:
    """A larger λ never increases the predicted risk of the optimised policy (same start)."""
    risks = []
    for lam in (0.0001, 100.0):
        pilco = small_pilco(seed=2)
        est = RiskEstimator([HalfspaceConstraint([1.0], 0.6)])
        safe = SafePILCO(pilco, est, 0.5, lam, max_attempts=1)
        pilco.optimize_policy(10, 1, objective=lambda s=safe, lam=lam: s.objective(lam))
        risks.append(safe.evaluate()[0])
    assert risks[1] < risks[0]


def test_invalid_settings_are_named() -> None:
    pilco = small_pilco()
    est = RiskEstimator([HalfspaceConstraint([1.0], 0.0)])
    for kwargs, name in [
        ({"threshold": 0.0}, "threshold"),
        ({"threshold": 0.1, "penalty": -1.0}, "penalty"),
        ({"threshold": 0.1, "increase": 1.0}, "increase"),
        ({"threshold": 0.1, "decrease": 0.0}, "decrease"),
        ({"threshold": 0.1, "max_attempts": 0}, "max_attempts"),
    ]:
        with pytest.raises(ValueError, match=name):
            SafePILCO(pilco, est, **kwargs)


class StepCounter(gym.Wrapper):
    steps = 0

    def step(self, action):
        StepCounter.steps += 1
        return super().step(action)


def test_loop_never_steps_the_environment_with_a_rejected_policy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safe_pilco.experiment.loop as loop
    from safe_pilco.experiment.config import load_experiment
    from safe_pilco.experiment.run_directory import read_metrics

    real_make_env = loop.make_env
    monkeypatch.setattr(loop, "make_env", lambda cfg: StepCounter(real_make_env(cfg)))
    StepCounter.steps = 0
    config = load_experiment(
        "linear-cars",
        [
            "horizon=5",
            "random_rollouts=1",
            "iterations=2",
            "controller.num_basis=4",
            "policy.maxiter=3",
            "policy.initial_restarts=1",
            "model.restarts=1",
            "model.maxiter=20",
            "safety.max_attempts=2",
            # unsafe unless car 1 is beyond 50 m: impossible within the horizon
            'safety.constraints=[{type = "halfspace", a = [-1.0, 0.0, 0.0, 0.0], b = -50.0}]',
        ],
    )
    rows = loop.run_experiment(config, tmp_path / "run", progress=lambda _m: None)
    assert [r["kind"] for r in rows] == ["random", "rejected", "rejected"]
    assert StepCounter.steps == 5  # only the random rollout's steps
    assert [r["kind"] for r in read_metrics(tmp_path / "run")] == ["random", "rejected", "rejected"]
    assert not (tmp_path / "run" / "episodes" / "001.npz").exists()
    decisions = (tmp_path / "run" / "decisions.jsonl").read_text().splitlines()
    assert len(decisions) == 2 and all('"executable": false' in d for d in decisions)


# ------------------------------------------------------------------ sampled verification
def _verifier(samples: int) -> SampledVerifier:
    return SampledVerifier([HalfspaceConstraint([1.0], 5.0)], samples, 0.95, seed=11)


def test_too_few_samples_reject_every_candidate_the_moment_matched_risk_accepts() -> None:
    """With S = 10 and no violation the 95% bound is 1 - 0.05^(1/10) = 0.259 >= ε = 0.1: each
    candidate passes the moment-matched test (scripted 0.01) and is rejected by the bound."""
    safe = SafePILCO(
        small_pilco(),
        RiskEstimator([HalfspaceConstraint([1.0], 5.0)]),
        0.1,
        2.0,
        max_attempts=3,
        verifier=_verifier(10),
    )
    Scripted(safe, [0.01, 0.01, 0.01])
    before = float(safe.pilco.controller.bias.detach())
    d = safe.optimize_policy()
    assert not d.accepted and not d.executable and d.source == "none"
    assert d.candidate_verdicts == ["samples"] * 3
    assert d.candidate_sampled_risks == [0.0] * 3
    assert d.candidate_sampled_bounds == [pytest.approx(1 - 0.05**0.1, rel=1e-9)] * 3
    assert safe.penalty == pytest.approx(2.0 * 1.5**3)  # λ rose as for any rejection
    assert float(safe.pilco.controller.bias.detach()) == before
    assert d.sampled_risk is None and d.verify_samples == 10 and d.verify_confidence == 0.95


def test_enough_samples_accept_and_the_decision_records_the_reproducible_check() -> None:
    pilco = small_pilco()
    safe = SafePILCO(
        pilco, RiskEstimator([HalfspaceConstraint([1.0], 5.0)]), 0.1, 2.0, verifier=_verifier(300)
    )
    d = safe.optimize_policy(maxiter=5, seed=0)
    assert d.accepted and d.candidate_verdicts == ["accepted"]
    again = _verifier(300)(pilco, draw=1)  # the same draw on the accepted policy
    assert (d.sampled_risk, d.sampled_risk_bound) == (again.estimate, again.upper_bound)
    assert d.sampled_risk_bound == clopper_pearson_upper(again.violating, 300, 0.95)
    assert d.to_dict()["candidate_sampled_bounds"] == [again.upper_bound]


def test_the_penalty_relaxes_only_when_the_sampled_bound_is_low_too() -> None:
    """Risk 0.01 < ¼ ε = 0.025, but the bound of 100 samples, 1 - 0.05^(1/100) = 0.0295, is not:
    λ is kept (with S = 300 the bound, 0.0099, is low as well and λ relaxes)."""
    for samples, relaxed in ((100, False), (300, True)):
        safe = SafePILCO(
            small_pilco(),
            RiskEstimator([HalfspaceConstraint([1.0], 5.0)]),
            0.1,
            2.0,
            verifier=_verifier(samples),
        )
        Scripted(safe, [0.01])
        d = safe.optimize_policy()
        assert d.accepted and d.candidate_sampled_risks == [0.0]
        assert safe.penalty == (pytest.approx(1.5) if relaxed else 2.0)


def test_a_previous_policy_that_fails_the_sampled_bound_is_not_kept() -> None:
    safe = SafePILCO(
        small_pilco(),
        RiskEstimator([HalfspaceConstraint([1.0], 5.0)]),
        0.1,
        1.0,
        max_attempts=1,
        verifier=_verifier(300),
    )
    script = Scripted(safe, [0.01])
    assert safe.optimize_policy().accepted
    safe.verifier = _verifier(10)  # now no policy can pass the bound
    script.risks += [0.9, 0.05]  # the new candidate fails the risk; the previous one passes it
    d = safe.optimize_policy()
    assert not d.executable and d.source == "none" and d.candidate_verdicts == ["risk"]
    assert d.candidate_sampled_bounds == [None]  # a candidate failing the risk is not sampled
