"""Sampled verification and the in-episode monitor in the learning loop: a rejection by the
sampled bound runs no environment step, the monitor hands over at the step the realised state
leaves the predicted tube (computed here from the episode file), what decisions.jsonl and
metrics.csv record, and one-line configuration errors."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy.stats import chi2

from safe_pilco.experiment import loop as loop_module
from safe_pilco.experiment.config import ConfigError, load_experiment, validate
from safe_pilco.experiment.loop import LearningLoop, run_experiment
from safe_pilco.experiment.run_directory import load_npz, read_metrics
from safe_pilco.safety.sampling import clopper_pearson_upper

ENV_ID = "SafePilcoTest/DriftingCart-v0"


class DriftingCart(gym.Env):
    """``p' = p + 0.2 v``, ``v' = 0.9 v + 0.3 u``; from the episode after the first
    ``drift_after`` resets on, a push of ``drift`` on ``p`` at every step from step 2: the GP,
    fitted on the first episodes, never saw it."""

    def __init__(self, drift_after: int = 2, drift: float = 0.01) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.drift_after, self.drift, self.resets = drift_after, drift, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.resets += 1
        self.t = 0
        self.x = np.array([0.6, 0.0]) + 0.01 * self.np_random.standard_normal(2)
        return self.x.copy(), {}

    def step(self, action):
        u = float(np.clip(action, -1.0, 1.0)[0])
        p, v = self.x
        self.x = np.array([p + 0.2 * v, 0.9 * v + 0.3 * u])
        if self.resets > self.drift_after and self.t >= 2:
            self.x[0] += self.drift
        self.t += 1
        return self.x.copy(), 0.0, False, False, {}


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=DriftingCart)


class StepCounter(gym.Wrapper):
    steps = 0

    def step(self, action):
        StepCounter.steps += 1
        return super().step(action)


def drift_config(**safety: Any) -> dict[str, Any]:
    return {
        "name": "drift",
        "env": ENV_ID,
        "horizon": 10,
        "random_rollouts": 2,
        "iterations": 1,
        "threads": 1,
        "initial_state": {"mean": [0.6, 0.0], "std": [0.01, 0.01]},
        "controller": {"type": "linear", "max_action": [1.0]},
        "cost": {"target": [0.0, 0.0], "weights": [1.0, 1.0]},
        "model": {"restarts": 1, "maxiter": 30, "type": "exact"},
        "policy": {"maxiter": 5, "initial_restarts": 1},
        "safety": {
            "enabled": True,
            "constraints": [{"type": "box", "low": [-3.0], "high": [3.0], "dims": [0]}],
            "threshold": 0.1,
            **safety,
        },
    }


DECISION_FIELDS = {
    "candidate_verdicts",
    "sampled_risk",
    "sampled_risk_bound",
    "verify_samples",
    "verify_confidence",
    "candidate_sampled_risks",
    "candidate_sampled_bounds",
}


def _decisions(run: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run / "decisions.jsonl").read_text().splitlines()]


def test_a_rejection_by_the_sampled_bound_runs_no_environment_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """S = 10 trajectories cannot certify ε = 0.1 (the bound is at least 1 - 0.05^(1/10) =
    0.2589): every candidate the moment-matched risk accepts is rejected, λ rises, and the
    iteration runs nothing on the environment."""
    real_make_env = loop_module.make_env
    monkeypatch.setattr(loop_module, "make_env", lambda cfg: StepCounter(real_make_env(cfg)))
    StepCounter.steps = 0
    config = validate(
        drift_config(verify="samples", verify_samples=10, max_attempts=2, penalty=4.0)
    )
    rows = run_experiment(config, tmp_path / "run", progress=lambda _m: None)
    assert [r["kind"] for r in rows] == ["random", "random", "rejected"]
    assert StepCounter.steps == 2 * 10  # the random rollouts' steps only
    (decision,) = _decisions(tmp_path / "run")
    assert DECISION_FIELDS <= set(decision)
    assert all(r < 0.1 for r in decision["candidate_risks"])  # the moment-matched test passed
    assert decision["candidate_verdicts"] == ["samples", "samples"]
    assert decision["executable"] is False and decision["sampled_risk"] is None
    for k, bound in zip(
        decision["candidate_sampled_risks"], decision["candidate_sampled_bounds"], strict=True
    ):
        assert bound == clopper_pearson_upper(round(10 * k), 10, 0.95) >= 0.25
    assert decision["next_penalty"] == pytest.approx(4.0 * 1.5**2)
    row = read_metrics(tmp_path / "run")[2]
    assert (row["kind"], row["steps"], row["verify_samples"], row["verify_confidence"]) == (
        "rejected",
        "0",
        "10",
        "0.95",
    )
    assert row["sampled_risk"] == "" and not (tmp_path / "run" / "episodes" / "002.npz").exists()


def _first_crossing(episode: dict[str, np.ndarray], dims: list[int], q: float) -> int | None:
    """The first step ``t >= 1`` whose realised state is outside the tube, from the episode
    file's states and predicted moments (explicit inverse)."""
    for t in range(1, episode["states"].shape[0]):
        d = episode["states"][t, dims] - episode["predicted_means"][t, dims]
        S = episode["predicted_covs"][t][np.ix_(dims, dims)]
        if float(d @ np.linalg.inv(S) @ d) > q:
            return t
    return None


@pytest.mark.parametrize("action", ["stop", "filter"])
def test_the_monitor_hands_over_where_the_drifting_system_leaves_the_tube(
    action: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_make_env = loop_module.make_env
    monkeypatch.setattr(loop_module, "make_env", lambda cfg: StepCounter(real_make_env(cfg)))
    StepCounter.steps = 0
    config = validate(
        drift_config(
            verify="samples",
            verify_samples=300,
            monitor=action,
            monitor_confidence=0.99,
            monitor_dims=[0, 1],
        )
    )
    messages: list[str] = []
    run_experiment(config, tmp_path / "run", progress=messages.append)
    ep = load_npz(tmp_path / "run" / "episodes" / "002.npz")
    t_star = _first_crossing(ep, [0, 1], chi2.ppf(0.99, 2))
    assert t_star is not None and t_star >= 3  # the drift starts at step 2
    assert ep["monitor_event_step"].tolist() == [t_star]
    assert ep["monitor_event_action"].tolist() == [action]
    assert float(ep["monitor_threshold"]) == pytest.approx(chi2.ppf(0.99, 2), rel=1e-12)
    row = read_metrics(tmp_path / "run")[2]
    assert (row["handovers"], row["handover_step"]) == ("1", str(t_star))
    assert int(row["monitor_exits"]) == int(ep["monitor_outside"].sum()) >= 1
    steps = int(row["steps"])
    if action == "stop":
        assert steps == t_star and StepCounter.steps == 2 * 10 + t_star
    else:  # the safety filter chose every action from the hand-over on
        assert steps == 10 and StepCounter.steps == 3 * 10
        assert ep["monitor_backup"].tolist() == [t >= t_star for t in range(10)]
        assert ep["monitor_filter_proposed"].shape == (10 - t_star, 1)
        assert int(row["interventions"]) == int(ep["monitor_filter_intervened"].sum())
    assert any(f"outside the predicted tube at step {t_star}" in m for m in messages), messages
    (decision,) = _decisions(tmp_path / "run")
    assert DECISION_FIELDS <= set(decision) and decision["candidate_verdicts"] == ["accepted"]
    assert float(row["sampled_risk"]) == decision["sampled_risk"]
    assert float(row["sampled_risk_bound"]) == pytest.approx(decision["sampled_risk_bound"])
    assert decision["sampled_risk_bound"] < 0.1


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["safety.verify='samples'", "model.type='sparse'"],
            r"^safety\.verify: 'samples' draws functions from the exact GP posterior, but "
            r"model\.type = 'sparse'",
        ),
        (
            ["safety.verify='samples'", "model.sparse_above=100"],
            r"^safety\.verify: .*model\.type = 'auto' turns sparse above model\.sparse_above = "
            r"100 transitions and the GP may be fitted to 275",
        ),
        (["safety.verify='sampled'"], r"^safety\.verify: expected 'none' or 'samples'"),
        (["safety.verify_samples=0"], r"^safety\.verify_samples: expected an integer in \[1, "),
        (["safety.verify_confidence=1.0"], r"^safety\.verify_confidence: expected 0 < "),
        (["safety.monitor='brake'"], r"^safety\.monitor: expected 'off', 'record', 'zero'"),
        (["safety.monitor='controller'"], r"^safety\.monitor_gain: expected the backup"),
        (
            ["safety.monitor='filter'", "filter.enabled=true"],
            r"^safety\.monitor: 'filter' hands over to the \[filter\] safety filter, which",
        ),
        (
            ["safety.monitor='record'", "safety.constraints=[]", "safety.enabled=false"],
            r"^safety\.monitor_dims: expected state indices to monitor",
        ),
        (["safety.monitor_gain=[1.0, 2.0]"], r"^safety\.monitor_gain: expected a list of rows"),
        (["safety.monitor_confidence=0"], r"^safety\.monitor_confidence: expected 0 < "),
    ],
)
def test_configuration_errors_are_one_line_and_name_the_key(
    overrides: list[str], message: str
) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        load_experiment("linear-cars", overrides)
    assert "\n" not in str(info.value)


def test_a_monitor_with_gp_mpc_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"^safety\.monitor: the monitor compares") as info:
        load_experiment("obstacle-avoidance-mpc", ["safety.monitor='record'"])
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["safety.monitor='controller'", "safety.monitor_gain=[[1.0, 2.0]]"],
            r"^safety\.monitor_gain: expected 1 row\(s\) of 4 numbers \(one row per action\), "
            r"got shape \(1, 2\)$",
        ),
        (
            [
                "safety.monitor='controller'",
                "safety.monitor_gain=[[0.0, 1.0, 0.0, 0.0]]",
                "safety.monitor_reference=[1.0]",
            ],
            r"^safety\.monitor_reference: expected 4 numbers, got 1$",
        ),
        (
            ["safety.monitor='record'", "safety.monitor_dims=[0, 4]"],
            re.escape("safety.monitor_dims: expected distinct indices in [0, 4), got [0, 4]"),
        ),
    ],
)
def test_sizes_that_do_not_fit_the_environment_are_one_line_errors(
    overrides: list[str], message: str, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        LearningLoop(load_experiment("linear-cars", overrides), tmp_path / "run")
    assert "\n" not in str(info.value)
