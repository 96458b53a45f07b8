"""Properties of configuration loading (safe_pilco.experiment.config) and of the loop's set-up.

Any override of any key with any value either gives a configuration that the learning loop
accepts, or a :class:`ConfigError` whose message starts with the key's name; a TOML file with a
random run name never yields a run directory outside ``runs/``.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco.experiment.config import (
    DEFAULTS,
    INT_BOUNDS,
    MAX_EXACT_DATA,
    MAX_MODEL_DATA,
    MAX_TRANSITIONS,
    ConfigError,
    apply_overrides,
    load_experiment,
    merged,
    to_toml,
    validate,
)
from safe_pilco.experiment.loop import LearningLoop
from safe_pilco.experiment.run_directory import RunDirectory


def _leaf_keys(table: dict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in table.items():
        if isinstance(v, dict) and k != "env_kwargs":
            keys.extend(_leaf_keys(v, f"{prefix}{k}."))
        else:
            keys.append(f"{prefix}{k}")
    return keys


KEYS = _leaf_keys(DEFAULTS)
BASES = ["mountain-car", "linear-cars", "pendulum-swingup"]

#: The documented upper bounds and one past each (issue 21): at a bound a key is accepted, or
#: rejected by a total (e.g. MAX_TRANSITIONS) with a message that still names the key.
BOUNDS = sorted(
    {high + d for _low, high, _note in INT_BOUNDS.values() for d in (0, 1)}
    | {b + d for b in (MAX_EXACT_DATA, MAX_MODEL_DATA, MAX_TRANSITIONS) for d in (0, 1)}
)

scalars = st.one_of(
    st.integers(-(2**40), 2**40),
    st.sampled_from(BOUNDS),
    st.sampled_from([0, 1, 2, -1, 3]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 0.5, 1.0, 1e-9, math.inf, -math.inf, math.nan]),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["../../etc/x", "/abs/path", "..", ".hidden", "a/b", "ok-name", "sin", "rbf"]),
)
values = st.one_of(
    scalars,
    st.lists(scalars, max_size=4),
    st.lists(st.floats(-10, 10), min_size=1, max_size=4),
    st.lists(st.lists(st.floats(-3, 3), min_size=1, max_size=3), max_size=3),
    st.dictionaries(
        st.sampled_from(["type", "low", "high", "dims", "a", "b"]), scalars, max_size=3
    ),
)


def _get(config: dict, key: str) -> object:
    node = config
    for p in key.split("."):
        node = node[p]
    return node


def _numbers_in(value: object) -> list[float]:
    if isinstance(value, bool):
        return []
    if isinstance(value, int | float):
        return [float(value)]
    if isinstance(value, list):
        return [x for v in value for x in _numbers_in(v)]
    if isinstance(value, dict):
        return [x for v in value.values() for x in _numbers_in(v)]
    return []


def _update(key: str, value: object) -> dict:
    parts = key.split(".")
    update: dict = {}
    node = update
    for p in parts[:-1]:
        node[p] = {}
        node = node[p]
    node[parts[-1]] = value
    return update


@given(base=st.sampled_from(BASES), key=st.sampled_from(KEYS), value=values)
def test_any_value_of_any_key_is_accepted_or_named(base: str, key: str, value: object) -> None:
    table = load_experiment(base).to_dict()
    try:
        config = validate(merged(table, _update(key, value)))
        with tempfile.TemporaryDirectory() as tmp:
            loop = LearningLoop(config, Path(tmp) / "run", progress=lambda _m: None)
            loop.env.close()
    except ConfigError as exc:
        top = key.split(".")[0]
        assert str(exc).startswith(top) or key in str(exc), f"{key}={value!r}: {exc}"
        return
    # Accepted: every number is finite, every leaf keeps the type of its default (ints may stand
    # for floats), the configuration round-trips through TOML and names a safe folder.
    for leaf in KEYS:
        got, default = _get(config.to_dict(), leaf), _get(DEFAULTS, leaf)
        for number in [] if leaf == "env_kwargs" else _numbers_in(got):
            assert math.isfinite(number), f"{leaf} = {got!r} accepted"
        if leaf != "env_kwargs" and not isinstance(default, list):
            kinds = (int, float) if isinstance(default, float) else (type(default),)
            assert isinstance(got, kinds), f"{leaf} = {got!r} accepted (default {default!r})"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.toml"
        path.write_text(to_toml(config))
        again = RunDirectory(tmp).read_config()
        validate(again)
        assert again == config
    out = (Path("runs") / f"{config.name}-seed{config.seed}").resolve()
    assert out.is_relative_to(Path("runs").resolve())


@given(text=st.text(max_size=40))
def test_override_strings_either_apply_or_raise_config_error(text: str) -> None:
    config = load_experiment("mountain-car")
    try:
        validate(apply_overrides(config, [text]))
    except ConfigError:
        pass


@pytest.mark.parametrize(
    "name", ["../../etc/x", "/etc/x", "..", ".", "a/../../b", "x/y", "", ".hidden", "a\\b", "a\0b"]
)
def test_run_names_that_would_leave_runs_are_rejected(name: str) -> None:
    table = load_experiment("mountain-car").to_dict()
    table["name"] = name
    with pytest.raises(ConfigError, match=r"^name: "):
        validate(table)
