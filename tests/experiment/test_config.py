"""Experiment configurations: built-ins, the TOML files in experiments/, overrides, validation."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

from safe_pilco.experiment.config import (
    DEFAULTS,
    INT_BOUNDS,
    MAX_CONSTRAINTS,
    MAX_DIM,
    MAX_EXACT_DATA,
    MAX_MODEL_DATA,
    MAX_TRANSITIONS,
    ConfigError,
    ExperimentConfig,
    apply_overrides,
    complete_config,
    list_experiments,
    load_experiment,
    read_toml,
    to_toml,
    validate,
)
from safe_pilco.experiment.loop import LearningLoop

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"
#: The built-in experiments: the TOML files of experiments/ (shipped as safe_pilco_experiments).
BUILTIN = list_experiments()


def test_the_builtins_are_the_toml_files_of_the_experiments_folder() -> None:
    assert BUILTIN == sorted(p.stem for p in EXPERIMENTS.glob("*.toml"))
    assert all(isinstance(load_experiment(name), ExperimentConfig) for name in BUILTIN)


@pytest.mark.parametrize("name", BUILTIN)
def test_toml_file_matches_the_builtin(name: str) -> None:
    from_file = load_experiment(str(EXPERIMENTS / f"{name}.toml"))
    assert from_file == load_experiment(name)


@pytest.mark.parametrize("name", BUILTIN)
def test_every_experiment_builds_its_environment_cost_and_constraints(
    name: str, tmp_path: Path
) -> None:
    loop = LearningLoop(load_experiment(name), tmp_path / name, progress=lambda _m: None)
    assert loop.raw_cost.state_dim == loop.state_dim
    assert loop.safety.enabled == bool(loop.safety.enabled and loop.constraints)
    loop.env.close()


def test_the_typed_configuration_is_frozen_and_validated_however_it_is_made() -> None:
    config = load_experiment("mountain-car")
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.horizon = 3  # type: ignore[misc]
    with pytest.raises(ConfigError, match=r"^horizon: expected an integer in \[1, 10000\], got 0$"):
        dataclasses.replace(config, horizon=0)
    assert dataclasses.replace(config, horizon=7).horizon == 7
    assert validate(config.to_dict()) == config and validate(config) is config
    with pytest.raises(ConfigError, match=r"^model\.restart: unknown configuration key \(known: "):
        validate({**config.to_dict(), "model": {"restart": 1}})
    with pytest.raises(ConfigError, match=r"^horizn: unknown configuration key"):
        validate({**config.to_dict(), "horizn": 1})


def test_toml_round_trip() -> None:
    config = load_experiment("obstacle-avoidance-multi")
    assert complete_config(tomllib.loads(to_toml(config))) == config


def test_overrides_parse_toml_values_and_name_unknown_keys() -> None:
    config = apply_overrides(
        load_experiment("mountain-car"),
        ["policy.maxiter=7", "normalize=false", "env_kwargs.init_std=0.1"],
    )
    assert config.policy.maxiter == 7 and config.normalize is False
    assert config.env_kwargs == {"init_std": 0.1}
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
    from safe_pilco.experiment.config import ConfigError

    with pytest.raises(ConfigError, match=r"^cost\.weights: .*rows of equal length"):
        load_experiment("mountain-car", ["cost.weights=[[0.0], [0.0, 0.0]]"])


#: The short version of every built-in experiment (the full ones are the `slow` runs).
SHORT = [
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
#: Metrics of the short runs as recorded before the package's redesign (one file, written once
#: by ``python tests/experiment/test_config.py --record``; never regenerated to make a test pass),
#: per computation path: "torch" or "fused-<row-pass ISA>".
RECORDED = Path(__file__).parent / "data" / "short_run_metrics.json"
#: metrics.csv columns that measure time (they differ between identical runs).
TIMING = ("model_seconds", "policy_seconds", "rollout_seconds")


def computation_path() -> str:
    from safe_pilco.moments import fused

    isa = fused.kernel_isa()
    return "torch" if isa is None else f"fused-{isa}"


def short_run_metrics(name: str, run_dir: Path) -> list[dict[str, str]]:
    """metrics.csv of the short run of ``name`` (timing columns removed)."""
    from safe_pilco.experiment.loop import run_experiment
    from safe_pilco.experiment.run_directory import read_metrics

    run_experiment(load_experiment(name, SHORT), run_dir, progress=lambda _m: None)
    return [{k: v for k, v in r.items() if k not in TIMING} for r in read_metrics(run_dir)]


@pytest.mark.parametrize("name", BUILTIN)
def test_every_experiment_runs_a_short_version_end_to_end(name: str, tmp_path: Path) -> None:
    """A short version of each built-in runs, and gives the metrics recorded before the
    redesign, bit for bit (where that computation path was recorded; the recorded columns)."""
    if name == "safe-swimmer":
        pytest.importorskip("mujoco", reason="the swimmer needs the optional extra [mujoco]")
    metrics = short_run_metrics(name, tmp_path / "run")
    assert len(metrics) == 2 and metrics[0]["kind"] == "random"
    assert metrics[1]["kind"] in ("learned", "rejected")
    if metrics[1]["kind"] == "learned":
        assert 1 <= int(metrics[1]["steps"]) <= 4
        assert math.isfinite(float(metrics[1]["realised_cost"]))
    recorded = json.loads(RECORDED.read_text())
    path = computation_path()
    if path not in recorded:
        pytest.skip(f"no metrics recorded for the {path} path (recorded: {sorted(recorded)})")
    # the columns of the record, bit for bit (columns added since, such as those of sampled
    # verification and of the monitor, are not in it)
    want = recorded[path][name]
    assert [{k: r[k] for k in w} for r, w in zip(metrics, want, strict=True)] == want


# ----------------------------------------------------------------- bounds on sizes (issue 21)
@pytest.mark.parametrize("key", sorted(INT_BOUNDS))
def test_every_integer_key_accepts_its_bound_and_rejects_one_more(key: str) -> None:
    low, high, _note = INT_BOUNDS[key]
    config = load_experiment("mountain-car", [f"{key}={high}"])
    node: object = config
    for part in key.split("."):
        node = getattr(node, part)
    assert node == high
    message = rf"^{re.escape(key)}: expected an integer in \[{low}, {high}\].*got {high + 1}$"
    with pytest.raises(ConfigError, match=message):
        load_experiment("mountain-car", [f"{key}={high + 1}"])
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: "):
        load_experiment("mountain-car", [f"{key}={low - 1}"])


def test_an_absurd_horizon_is_rejected_with_the_bound_named() -> None:
    with pytest.raises(ConfigError) as info:
        load_experiment("mountain-car", ["horizon=1000000000"])
    assert str(info.value) == "horizon: expected an integer in [1, 10000], got 1000000000"


def _numbers_list(n: int, value: float = 1.0) -> str:
    return "[" + ", ".join([repr(value)] * n) + "]"


#: (key, its bound, the overrides that give that key n entries)
LIST_KEYS: list[tuple[str, int, Callable[[int], list[str]]]] = [
    (
        "initial_state.mean",
        MAX_DIM,
        lambda n: [
            f"initial_state.mean={_numbers_list(n)}",
            f"initial_state.std={_numbers_list(n)}",
        ],
    ),
    ("cost.target", MAX_DIM, lambda n: [f"cost.target={_numbers_list(n)}"]),
    ("cost.weights", MAX_DIM, lambda n: [f"cost.weights={_numbers_list(n)}"]),
    ("cost.weights[0]", MAX_DIM, lambda n: [f"cost.weights=[{_numbers_list(n)}]"]),
    ("controller.max_action", MAX_DIM, lambda n: [f"controller.max_action={_numbers_list(n)}"]),
    ("angle_dims", MAX_DIM, lambda n: [f"angle_dims=[{', '.join(['0'] * n)}]"]),
    ("mpc.action_weights", MAX_DIM, lambda n: [f"mpc.action_weights={_numbers_list(n)}"]),
    ("mpc.state_weights", MAX_DIM, lambda n: [f"mpc.state_weights={_numbers_list(n)}"]),
    (
        "safety.constraints",
        MAX_CONSTRAINTS,
        lambda n: ["safety.constraints=[" + ", ".join(['{type = "circle"}'] * n) + "]"],
    ),
    (
        "safety.constraints[0].dims",
        MAX_DIM,
        lambda n: [f'safety.constraints=[{{type = "box", dims = {_numbers_list(n, 0)}}}]'],
    ),
]


@pytest.mark.parametrize(
    ("key", "bound", "overrides"), LIST_KEYS, ids=[k for k, _b, _o in LIST_KEYS]
)
def test_every_list_accepts_its_bound_and_rejects_one_more(
    key: str, bound: int, overrides: Callable[[int], list[str]]
) -> None:
    load_experiment("mountain-car", overrides(bound))
    message = rf"^{re.escape(key)}: expected at most {bound} entries, got {bound + 1}$"
    with pytest.raises(ConfigError, match=message):
        load_experiment("mountain-car", overrides(bound + 1))


def test_the_recorded_transitions_are_bounded() -> None:
    """horizon × (random_rollouts + iterations) is every transition the run keeps."""
    at_bound = ["horizon=10000", "random_rollouts=50", "iterations=50", "model.max_data=1000"]
    assert 10000 * 100 == MAX_TRANSITIONS
    load_experiment("mountain-car", at_bound)
    with pytest.raises(
        ConfigError,
        match=r"^horizon × \(random_rollouts \+ iterations\): 10000 × \(50 \+ 51\) = 1010000 "
        rf"transitions, expected at most {MAX_TRANSITIONS}",
    ):
        load_experiment("mountain-car", [*at_bound, "iterations=51"])


def test_an_exact_gp_without_max_data_is_bounded_by_the_total_data() -> None:
    """With model.type = "exact" and max_data = 0 the n × n kernel matrices grow with every
    episode: n = horizon × (random_rollouts + iterations) must stay within MAX_EXACT_DATA."""
    exact = ["model.type='exact'", "random_rollouts=1"]
    load_experiment("mountain-car", [*exact, "horizon=100", "iterations=99"])  # n = 10000
    assert 100 * 100 == MAX_EXACT_DATA
    over = [*exact, "horizon=73", "iterations=136"]  # 73 × 137 = 10001
    with pytest.raises(ConfigError) as info:
        load_experiment("mountain-car", over)
    message = str(info.value)
    assert message.startswith("model.max_data: the exact GP")
    assert "10001 transitions" in message and f"at most {MAX_EXACT_DATA}" in message
    assert "horizon × (random_rollouts + iterations) = 73 × (1 + 136) = 10001" in message
    # either fix named in the message is accepted
    load_experiment("mountain-car", [*over, f"model.max_data={MAX_EXACT_DATA}"])
    load_experiment("mountain-car", [*over, "model.type='auto'"])
    with pytest.raises(ConfigError, match=r"^model\.max_data: the exact GP .* 10001 transitions"):
        load_experiment("mountain-car", [*over, f"model.max_data={MAX_EXACT_DATA + 1}"])


def test_a_sparse_gp_without_max_data_is_bounded_by_the_total_data() -> None:
    at_bound = ["horizon=1000", "random_rollouts=50", "iterations=50"]  # n = 100000
    assert 1000 * 100 == MAX_MODEL_DATA
    for kind in ("auto", "sparse"):
        load_experiment("mountain-car", [*at_bound, f"model.type='{kind}'"])
        over = [*at_bound, "iterations=51", f"model.type='{kind}'"]
        with pytest.raises(ConfigError, match=r"^model\.max_data: the sparse GP .* 101000 "):
            load_experiment("mountain-car", over)
        load_experiment("mountain-car", [*over, f"model.max_data={MAX_MODEL_DATA}"])


def _toml_files() -> list[Path]:
    return sorted(EXPERIMENTS.glob("*.toml"))


@pytest.mark.parametrize("name", BUILTIN)
def test_every_builtin_experiment_validates(name: str) -> None:
    assert validate(load_experiment(name).to_dict()) == load_experiment(name)


@pytest.mark.parametrize("path", _toml_files(), ids=lambda p: p.name)
def test_every_experiment_file_validates(path: Path) -> None:
    validate(read_toml(path))
    assert _toml_files(), "no experiments/*.toml found"


# ------------------------------------------------------- keys of earlier versions (issue 22)
@pytest.mark.parametrize("how", ["complete_config", "a TOML file"])
def test_policy_batched_false_of_earlier_versions_is_dropped_and_true_refused(
    how: str, tmp_path: Path
) -> None:
    """Batched policy restarts were removed: ``policy.batched = false`` (what run directories
    and written-out experiments of earlier versions hold) reads as if absent; any other value
    is a ConfigError saying why."""
    path = tmp_path / "old.toml"
    text = to_toml(load_experiment("mountain-car")).replace(
        "\ninitial_restarts = 2\n", "\ninitial_restarts = 2\nbatched = {}\n"
    )

    def read(value: str) -> ExperimentConfig:
        path.write_text(text.format(value))
        if how == "complete_config":
            return complete_config(read_toml(path))
        return load_experiment(str(path))

    assert read("false") == load_experiment("mountain-car")
    assert "batched" not in DEFAULTS["policy"]
    for value in ("true", '"no"', "0"):
        with pytest.raises(
            ConfigError,
            match=r"^policy\.batched: batched restarts were removed \(sequential restarts give "
            r"the same policies\); delete the key$",
        ):
            read(value)
    with pytest.raises(ConfigError, match=r"^policy\.batched: unknown configuration key"):
        load_experiment("mountain-car", ["policy.batched=false"])


# ------------------------------------------------- configuration input errors (issue 21, item 8)
def test_a_toml_file_that_is_not_utf8_is_a_config_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes('name = "café"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not UTF-8 text"):
        load_experiment(str(path))
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not UTF-8 text"):
        read_toml(path)


def test_a_utf8_byte_order_mark_is_allowed(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes("\ufeff".encode() + b'env = "SafePilco/LinearCars-v0"\n')
    assert read_toml(path) == {"env": "SafePilco/LinearCars-v0"}


@pytest.mark.parametrize("name", ["nosuch.toml", "configs/nosuch", "configs/nosuch.toml"])
def test_a_missing_file_says_no_such_file(name: str, tmp_path: Path) -> None:
    path = str(tmp_path / name) if "/" in name else name
    with pytest.raises(ConfigError, match=rf"^{re.escape(path)}: no such file$"):
        load_experiment(path)
    with pytest.raises(ConfigError, match=rf"^{re.escape(path)}: no such file$"):
        read_toml(path)


def test_a_bare_unknown_name_still_lists_the_builtins() -> None:
    with pytest.raises(ConfigError, match=r"not a built-in experiment \(.*mountain-car.*\)"):
        load_experiment("nosuch")


@pytest.mark.parametrize("name", ["folder", "folder.toml"])
def test_a_directory_is_a_config_error(name: str, tmp_path: Path) -> None:
    path = tmp_path / name
    path.mkdir()
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: is a directory"):
        load_experiment(str(path))
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: is a directory"):
        read_toml(path)


def test_invalid_toml_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("horizon = = 3\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not valid TOML"):
        read_toml(path)


def test_an_unreadable_file_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As a PermissionError from reading (chmod 0 does not stop root, so it is simulated)."""
    path = tmp_path / "secret.toml"
    path.write_text('env = "x"\n')

    def refuse(self: Path) -> bytes:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_bytes", refuse)
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: cannot read \(Permission"):
        read_toml(path)
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: cannot read \(Permission"):
        load_experiment(str(path))


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes here")
def test_a_named_pipe_is_not_read(tmp_path: Path) -> None:
    """Reading a FIFO would block until a writer comes: it is refused before any read."""
    path = tmp_path / "pipe.toml"
    os.mkfifo(path)
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not a regular file$"):
        load_experiment(str(path))


def test_read_toml_reads_a_table(tmp_path: Path) -> None:
    path = tmp_path / "ok.toml"
    path.write_text("horizon = 7\n[model]\nmax_data = 5\n")
    assert read_toml(str(path)) == {"horizon": 7, "model": {"max_data": 5}}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("=3", r"^--set '=3': empty key$"),
        (" =3", r"^--set ' =3': empty key$"),
        ("a..b=1", r"^--set 'a\.\.b=1': empty part in key 'a\.\.b'"),
        ("model.=1", r"^--set 'model\.=1': empty part in key 'model\.'"),
        (".horizon=1", r"^--set '\.horizon=1': empty part in key '\.horizon'"),
    ],
)
def test_an_empty_override_key_is_named(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_experiment("mountain-car", [override])


if (
    __name__ == "__main__"
):  # python tests/experiment/test_config.py --record (adds this machine's path)
    import sys
    import tempfile

    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/experiment/test_config.py --record")
    data = json.loads(RECORDED.read_text()) if RECORDED.exists() else {}
    path = computation_path()
    with tempfile.TemporaryDirectory() as tmp:
        data[path] = {n: short_run_metrics(n, Path(tmp) / n) for n in BUILTIN}
    RECORDED.parent.mkdir(exist_ok=True)
    RECORDED.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"{RECORDED}: recorded the {path} path")
