"""Experiment configurations: built-ins, the TOML files in experiments/, overrides, validation."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from safe_pilco.experiments import (
    BUILTIN,
    DEFAULTS,
    ConfigError,
    _merge,
    apply_overrides,
    list_experiments,
    load_experiment,
    to_toml,
)
from safe_pilco.loop import LearningLoop

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_toml_file_matches_the_builtin(name: str) -> None:
    from_file = load_experiment(str(EXPERIMENTS / f"{name}.toml"))
    assert from_file == load_experiment(name)


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_every_experiment_builds_its_environment_cost_and_constraints(
    name: str, tmp_path: Path
) -> None:
    loop = LearningLoop(load_experiment(name), tmp_path / name, progress=lambda _m: None)
    assert loop.raw_cost.state_dim == loop.state_dim
    assert bool(loop.safety["enabled"]) == bool(loop.safety["enabled"] and loop.constraints)
    loop.env.close()


def test_toml_round_trip() -> None:
    config = load_experiment("obstacle-avoidance-multi")
    assert _merge(DEFAULTS, tomllib.loads(to_toml(config))) == config


def test_overrides_parse_toml_values_and_name_unknown_keys() -> None:
    config = apply_overrides(
        load_experiment("mountain-car"),
        ["policy.maxiter=7", "normalize=false", "env_kwargs.init_std=0.1"],
    )
    assert config["policy"]["maxiter"] == 7 and config["normalize"] is False
    assert config["env_kwargs"] == {"init_std": 0.1}
    with pytest.raises(ConfigError, match=r"controller\.nbasis"):
        load_experiment("mountain-car", ["controller.nbasis=3"])
    with pytest.raises(ConfigError, match="expected key=value"):
        load_experiment("mountain-car", ["horizon"])


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("horizon=0", "horizon"),
        ("subs=1.5", "subs"),
        ('controller.type="mlp"', "controller.type"),
        ("safety.threshold=1.5", "safety.threshold"),
        ('cost.on="pixels"', "cost.on"),
        ("model.noise_floor=-1", "model.noise_floor"),
        ('env="SafePilco/NoSuchEnv-v0"', "env"),
        ("initial_state.std=[0.1]", "initial_state.std"),
    ],
)
def test_invalid_values_name_the_key(override: str, key: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config = load_experiment("mountain-car", [override])
        LearningLoop(config, tmp_path / "x", progress=lambda _m: None)


def test_unknown_experiment_lists_the_builtins() -> None:
    with pytest.raises(ConfigError, match="mountain-car"):
        load_experiment("no-such-experiment")
    assert "linear-cars" in list_experiments()


def test_ragged_cost_weights_are_a_config_error_naming_the_key() -> None:
    """Found by the slow property profile: rows of different lengths reached torch.tensor and
    raised a ValueError that named no key."""
    from safe_pilco.experiments import ConfigError

    with pytest.raises(ConfigError, match=r"^cost\.weights: .*rows of equal length"):
        load_experiment("mountain-car", ["cost.weights=[[0.0], [0.0, 0.0]]"])


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_every_experiment_runs_a_short_version_end_to_end(name: str, tmp_path: Path) -> None:
    """A short version of each built-in (the full ones are the `slow` end-to-end runs)."""
    if name == "safe-swimmer":
        pytest.importorskip("mujoco", reason="the swimmer needs the optional extra [mujoco]")
    from safe_pilco.loop import run_experiment
    from safe_pilco.runs import read_metrics

    short = [
        "horizon=4",
        "random_rollouts=1",
        "iterations=1",
        "controller.num_basis=3",
        "model.restarts=1",
        "model.maxiter=5",
        "policy.maxiter=2",
        "policy.initial_restarts=1",
        "threads=1",
    ]
    config = load_experiment(name, short)
    rows = run_experiment(config, tmp_path / "run", progress=lambda _m: None)
    assert len(rows) == 2 and rows[0]["kind"] == "random"
    metrics = read_metrics(tmp_path / "run")
    assert len(metrics) == 2
    assert rows[1]["kind"] in ("learned", "rejected")
    if rows[1]["kind"] == "learned":
        assert 1 <= int(metrics[1]["steps"]) <= 4
        assert math.isfinite(float(metrics[1]["realised_cost"]))
