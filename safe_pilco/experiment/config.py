"""Experiment configurations: the built-in TOML files, user TOML files, overrides, TOML output.

A configuration is an :class:`~safe_pilco.experiment.schema.ExperimentConfig` (the schema, its
defaults and its validation are in :mod:`safe_pilco.experiment.schema`). The built-in experiments
are the TOML files of the repository's ``experiments/`` folder, shipped in the wheel as the
package ``safe_pilco_experiments``: ``safe-pilco run NAME`` reads ``NAME.toml`` from there, and
``safe-pilco run path/to/file.toml`` reads any file. ``--set key=value`` overrides may change any
known key. Unknown keys and values of the wrong type are errors that name the key.
"""

from __future__ import annotations

import copy
import functools
import os
import re
import stat
import tomllib
from collections.abc import Mapping
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from .schema import (
    DEFAULTS,
    INT_BOUNDS,
    MAX_CONSTRAINTS,
    MAX_DIM,
    MAX_EXACT_DATA,
    MAX_MODEL_DATA,
    MAX_TRANSITIONS,
    TOML_INT_MAX,
    ConfigError,
    ControllerConfig,
    CostConfig,
    ExperimentConfig,
    FilterConfig,
    InitialStateConfig,
    ModelConfig,
    MPCConfig,
    PolicyConfig,
    SafetyConfig,
    SuccessConfig,
    from_table,
)

__all__ = [
    "DEFAULTS",
    "INT_BOUNDS",
    "MAX_CONSTRAINTS",
    "MAX_DIM",
    "MAX_EXACT_DATA",
    "MAX_MODEL_DATA",
    "MAX_TRANSITIONS",
    "TOML_INT_MAX",
    "ConfigError",
    "ControllerConfig",
    "CostConfig",
    "ExperimentConfig",
    "FilterConfig",
    "InitialStateConfig",
    "MPCConfig",
    "ModelConfig",
    "PolicyConfig",
    "SafetyConfig",
    "SuccessConfig",
    "apply_overrides",
    "complete_config",
    "list_experiments",
    "load_experiment",
    "merged",
    "read_toml",
    "to_toml",
    "validate",
]


# ---------------------------------------------------------------------------- the built-ins
def _experiments_folder() -> Traversable:
    """The built-in experiments' folder: the installed package ``safe_pilco_experiments``, or,
    in a source checkout whose editable install predates that package, ``experiments/``."""
    try:
        return resources.files("safe_pilco_experiments")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "experiments"


def list_experiments() -> list[str]:
    """The names of the built-in experiments (the ``*.toml`` files of ``experiments/``).

    Example:
        >>> "mountain-car" in list_experiments()
        True
    """
    return sorted(
        f.name.removesuffix(".toml")
        for f in _experiments_folder().iterdir()
        if f.name.endswith(".toml") and f.is_file()
    )


@functools.cache
def _builtin_table(name: str) -> dict[str, Any]:
    text = _experiments_folder().joinpath(f"{name}.toml").read_text(encoding="utf-8")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"experiments/{name}.toml: not valid TOML: {exc}") from exc


# ----------------------------------------------------------------------- tables and overrides
def merged(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``update``'s values, table by table (``env_kwargs`` is replaced whole);
    neither is changed. Keys are not checked here (:func:`validate` does).

    Example:
        >>> merged({"model": {"restarts": 2, "maxiter": 100}}, {"model": {"restarts": 1}})
        {'model': {'restarts': 1, 'maxiter': 100}}
    """
    out = copy.deepcopy(dict(base))
    for key, value in update.items():
        if isinstance(out.get(key), dict) and isinstance(value, dict) and key != "env_kwargs":
            out[key] = merged(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def validate(config: ExperimentConfig | Mapping[str, Any]) -> ExperimentConfig:
    """The validated configuration of a table (keys not given take their defaults); an
    :class:`ExperimentConfig` is returned as it is (it was validated when it was made).
    Raises :class:`ConfigError` naming the key.

    Example:
        >>> validate({"env": "SafePilco/LinearCars-v0", "model": {"restarts": 1}}).model.restarts
        1
        >>> validate({"env": "SafePilco/LinearCars-v0", "model": {"restart": 1}})
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: model.restart: unknown configuration key (known: inducing, max_data, maxiter, noise_floor, restarts, sparse_above, type)
    """
    if isinstance(config, ExperimentConfig):
        return config
    if not isinstance(config, Mapping):
        raise ConfigError(f"expected a configuration table, got {config!r}")
    return from_table(ExperimentConfig, dict(config))


def complete_config(table: Mapping[str, Any]) -> ExperimentConfig:
    """A configuration table (from TOML) completed with the defaults and validated; unknown
    keys are a :class:`ConfigError` naming them.

    ``policy.batched``, a key of earlier versions that run directories' ``config.toml`` may
    hold, is dropped when ``false`` (what every run now does) and refused otherwise.

    Example:
        >>> complete_config({"env": "SafePilco/LinearCars-v0", "policy": {"batched": False}}).policy
        PolicyConfig(maxiter=50, restarts=1, initial_restarts=2)
    """
    return validate(_without_removed_keys(table))


def _without_removed_keys(table: Mapping[str, Any]) -> Mapping[str, Any]:
    """``table`` without ``policy.batched = false``; :class:`ConfigError` for any other value."""
    policy = table.get("policy")
    if not isinstance(policy, dict) or "batched" not in policy:
        return table
    if policy["batched"] is not False:
        raise ConfigError(
            "policy.batched: batched restarts were removed (sequential restarts give the same "
            "policies); delete the key"
        )
    return {**table, "policy": {k: v for k, v in policy.items() if k != "batched"}}


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(config: ExperimentConfig, overrides: list[str]) -> ExperimentConfig:
    """Apply ``key.sub=value`` overrides (values in TOML syntax; bare words are strings); the
    result is validated once, after all of them.

    Example:
        >>> config = load_experiment("mountain-car")
        >>> apply_overrides(config, ["policy.maxiter=7", "env_kwargs.init_std=0.1"]).policy.maxiter
        7
    """
    table = config.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        parts = [p.strip() for p in key.split(".")]
        if not key.strip():
            raise ConfigError(f"--set {item!r}: empty key")
        if not all(parts):
            raise ConfigError(
                f"--set {item!r}: empty part in key {key.strip()!r} (expected names joined by "
                "single dots, e.g. model.max_data)"
            )
        value = _parse_value(text.strip())
        if parts[0] == "env_kwargs" and len(parts) > 1:
            if len(parts) != 2:
                raise ConfigError(f"{'.'.join(parts)}: expected env_kwargs.NAME=value")
            kwargs = table["env_kwargs"]
            table["env_kwargs"] = {**(kwargs if isinstance(kwargs, dict) else {}), parts[1]: value}
            continue
        update: dict[str, Any] = {}
        node = update
        for p in parts[:-1]:
            node[p] = {}
            node = node[p]
        node[parts[-1]] = value
        table = merged(table, update)
    return validate(table)


# ------------------------------------------------------------------------------- reading files
def read_toml(path: Path | str) -> dict[str, Any]:
    """The table in a TOML file; :class:`ConfigError` naming the file when it is missing, not a
    regular file, unreadable, not UTF-8 text or not valid TOML (a leading UTF-8 byte-order mark
    is allowed).

    Example:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = (Path(d) / "a.toml").write_text('horizon = 30' + chr(10) + '[cost]' + chr(10) + 'width = 0.5')
        ...     read_toml(Path(d) / "a.toml")
        {'horizon': 30, 'cost': {'width': 0.5}}
        >>> read_toml("no-such.toml")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.ConfigError: no-such.toml: no such file
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        raise ConfigError(f"{path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except ValueError as exc:  # e.g. an embedded NUL character
        raise ConfigError(f"{str(path)!r}: not a valid file name ({exc})") from exc
    if stat.S_ISDIR(mode):
        raise ConfigError(f"{path}: is a directory, not a TOML file")
    if not stat.S_ISREG(mode):
        raise ConfigError(f"{path}: not a regular file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
            "TOML files are UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def _looks_like_path(name: str) -> bool:
    """A ``safe-pilco run`` argument meant as a file: it ends with .toml or has a separator."""
    separators = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    return name.endswith(".toml") or any(sep in name for sep in separators)


def load_experiment(name_or_path: str, overrides: list[str] | None = None) -> ExperimentConfig:
    """A validated configuration from a built-in name or a TOML file, with overrides applied.

    A name that ends with ``.toml`` or contains a path separator is a file (:func:`read_toml`'s
    errors name it); any other name must be a built-in experiment.

    Example:
        >>> config = load_experiment("mountain-car", ["policy.maxiter=20"])
        >>> config.name, config.policy.maxiter, config.model.restarts
        ('mountain-car', 20, 2)
    """
    if name_or_path in list_experiments():
        config = complete_config(_builtin_table(name_or_path))
    elif _looks_like_path(name_or_path):
        config = complete_config(read_toml(name_or_path))
    else:
        raise ConfigError(
            f"experiment {name_or_path!r}: not a built-in experiment "
            f"({', '.join(list_experiments())}) nor a .toml file"
        )
    return apply_overrides(config, overrides) if overrides else config


# --------------------------------------------------------------------------------- TOML output
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_key(key: Any) -> str:
    key = str(key)
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_toml(config: ExperimentConfig) -> str:
    """The configuration as TOML: the top-level keys, then one ``[table]`` per table (lists of
    tables inline); :func:`complete_config` of what it writes is equal to ``config``.

    Example:
        >>> config = load_experiment("linear-cars")
        >>> complete_config(tomllib.loads(to_toml(config))) == config
        True
    """
    table = config.to_dict()
    lines = [
        f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)
    ]
    for k, v in table.items():
        if isinstance(v, dict):
            lines.append(f"\n[{_toml_key(k)}]")
            lines.extend(f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"
