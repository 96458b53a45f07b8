"""What a sweep runs: parsing seeds and grids, safe member names, the members of a grid."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_pilco.sweep import SweepError, expand, member_dir, parse_grid, parse_seeds, safe_name


def test_parse_seeds_ranges_and_lists() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,2,5-6") == [0, 2, 5, 6]
    assert parse_seeds("7") == [7]
    for bad, needle in [("3-1", "empty"), ("a", "integers"), ("-1", "integers"), ("1,1", "twice")]:
        with pytest.raises(SweepError, match=needle) as info:
            parse_seeds(bad)
        assert "--seeds" in str(info.value)


def test_parse_grid_keeps_toml_values_and_rejects_ambiguity() -> None:
    grid = parse_grid(["safety.threshold=0.01,0.05", "initial_state.std=[0.1, 0.2],[0.3, 0.4]"])
    assert grid == [
        ("safety.threshold", ["0.01", "0.05"]),
        ("initial_state.std", ["[0.1, 0.2]", "[0.3, 0.4]"]),
    ]
    assert parse_grid(['name="a,b",c']) == [("name", ['"a,b"', "c"])]
    for bad, needle in [
        (["horizon"], "key=value"),
        (["horizon=5,"], "non-empty"),
        (["seed=1,2"], "--seeds"),
        (["threads=1,2"], "threads"),
        (["horizon=5,5"], "twice"),
        (["horizon=5", "horizon=6"], "twice"),
    ]:
        with pytest.raises(SweepError, match=needle):
            parse_grid(bad)


# ------------------------------------------------------------------------------ member names
SAFE = re.compile(r"^[A-Za-z0-9_+][A-Za-z0-9._+-]*$")


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80))
def test_safe_name_is_a_plain_component(text: str) -> None:
    name = safe_name(text)
    assert SAFE.fullmatch(name), name
    assert len(name) <= 60 + 9
    if SAFE.fullmatch(text) and len(text) <= 60:  # fullmatch: `$` alone accepts a trailing newline
        assert name == text  # clean values stay readable


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30), st.text(max_size=30))
def test_different_values_get_different_names(a: str, b: str) -> None:
    if a != b:
        assert safe_name(a) != safe_name(b)


def test_member_directories_stay_inside_the_sweep(tmp_path: Path) -> None:
    values = ["../x", "/etc/passwd", "..", ".", "a/b", "a_b", "~", "-rf", "x" * 300]
    members = expand([("env_kwargs.path", values)], [0, 1])
    assert len({m.id for m in members}) == len(values) * 2
    for m in members:
        path = member_dir(tmp_path, m)
        assert path.resolve().parent == tmp_path.resolve()
        assert "/" not in m.id and not m.id.startswith((".", "-"))


def test_expand_is_the_cartesian_product_of_grid_and_seeds() -> None:
    grid = [("a", ["1", "2"]), ("b", ["x", "y", "z"])]
    members = expand(grid, [3, 4])
    expected = [
        ((("a", a), ("b", b)), s) for a in ("1", "2") for b in ("x", "y", "z") for s in (3, 4)
    ]
    assert [(m.params, m.seed) for m in members] == expected
    assert members[0].overrides() == ["a=1", "b=x", "seed=3"]
    assert [m.id for m in expand([], [0, 1])] == ["seed0", "seed1"]
