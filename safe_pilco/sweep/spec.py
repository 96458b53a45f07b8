"""What a sweep runs: its seeds and grid, its members and each member's configuration.

A sweep is an experiment, ``--set`` overrides, a grid (``key -> values``, the values kept as TOML
text) and a list of seeds (:func:`parse_seeds`, :func:`parse_grid`). Its members are the cartesian
product ``grid cells × seeds`` (:func:`expand`), each with a file-name-safe id
(:func:`safe_name`) that is the name of its run directory under the sweep folder
(:func:`member_dir`). :class:`SweepSpec` is the whole specification, stored as ``DIR/sweep.json``
and compared on every re-run; :func:`member_config` is one member's validated configuration.
"""

from __future__ import annotations

import hashlib
import itertools
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..experiment.config import ConfigError, ExperimentConfig, apply_overrides, load_experiment

#: The sweep's specification in the sweep folder.
SPEC_FILE = "sweep.json"


class SweepError(ConfigError):
    """A sweep cannot run as asked (bad seeds or grid, another spec in the folder, ...).

    Example:
        >>> try:
        ...     parse_seeds("3-1")
        ... except SweepError as error:
        ...     print(error)
        --seeds '3-1': range '3-1' is empty (expected low-high)
    """


# --------------------------------------------------------------------------------- parsing
def parse_seeds(text: str) -> list[int]:
    """Seeds from ``"0-9"``, ``"0,3,5"`` or a mix (``"0-4,10"``); ranges are inclusive.

    Example:
        >>> parse_seeds("0-3,10")
        [0, 1, 2, 3, 10]
        >>> parse_seeds("1,1")
        Traceback (most recent call last):
        ...
        safe_pilco.sweep.spec.SweepError: --seeds '1,1': a seed is listed twice
    """
    seeds: list[int] = []
    for part in (p.strip() for p in str(text).split(",")):
        match = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if not match:
            raise SweepError(
                f"--seeds {text!r}: expected non-negative integers or ranges like 0-9, got {part!r}"
            )
        lo = int(match.group(1))
        hi = int(match.group(2)) if match.group(2) is not None else lo
        if hi < lo:
            raise SweepError(f"--seeds {text!r}: range {part!r} is empty (expected low-high)")
        seeds.extend(range(lo, hi + 1))
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"--seeds {text!r}: a seed is listed twice")
    return seeds


def _split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` at commas outside brackets, braces and quotes (TOML values)."""
    values, depth, quote, current = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    values.append("".join(current).strip())
    return values


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["key=v1,v2", ...]`` -> ``[(key, [v1, v2]), ...]`` (values kept as TOML text).

    Example:
        >>> parse_grid(["safety.enabled=true,false", "cost.weights=[1, 2],[3, 4]"])
        [('safety.enabled', ['true', 'false']), ('cost.weights', ['[1, 2]', '[3, 4]'])]
    """
    grid: list[tuple[str, list[str]]] = []
    for item in items:
        if "=" not in item:
            raise SweepError(f"--grid {item!r}: expected key=value1,value2,...")
        key, text = (s.strip() for s in item.split("=", 1))
        values = _split_values(text)
        if not key or any(v == "" for v in values):
            raise SweepError(f"--grid {item!r}: expected a key and non-empty values")
        if key == "seed":
            raise SweepError(f"--grid {item!r}: give seeds with --seeds, not as a grid key")
        if key == "threads":
            raise SweepError(f"--grid {item!r}: threads are set per worker, not a grid key")
        if key in (k for k, _ in grid):
            raise SweepError(f"--grid {item!r}: key {key!r} is given twice")
        if len(set(values)) != len(values):
            raise SweepError(f"--grid {item!r}: a value is listed twice")
        grid.append((key, values))
    return grid


def override_key(item: str) -> str:
    """The key of a ``key=value`` override.

    Example:
        >>> override_key(" horizon = 30")
        'horizon'
    """
    return item.split("=", 1)[0].strip()


# --------------------------------------------------------------------------------- members
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def safe_name(text: str, *, limit: int = 60) -> str:
    """A file-name component made of ``[A-Za-z0-9._+-]`` only, never starting with ``.`` or ``-``.

    Anything else becomes ``_``; when that (or truncation to ``limit`` characters) changed the
    text, 8 hex digits of the SHA-256 of the original are appended so that different values never
    share a name. ``"../x"`` becomes ``"_._x-<hash>"``: a name cannot leave its folder.

    Example:
        >>> safe_name("horizon-30")  # already safe: unchanged
        'horizon-30'
        >>> name = safe_name("../x")
        >>> name[:5], len(name)  # a leading "." and the "/" replaced, 8 hex digits appended
        ('_._x-', 13)
    """
    clean = _UNSAFE.sub("_", text)
    clean = re.sub(r"^[.-]", "_", clean)
    clean = clean[:limit] or "_"
    if clean != text:
        clean = f"{clean}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"
    return clean


@dataclass(frozen=True)
class Member:
    """One run of a sweep: a grid cell ``params ((key, value text), ...)`` and a ``seed``.

    Example:
        >>> member = Member("horizon-30_seed2", (("horizon", "30"),), 2)
        >>> member.overrides()
        ['horizon=30', 'seed=2']
    """

    id: str
    params: tuple[tuple[str, str], ...]
    seed: int

    def overrides(self) -> list[str]:
        """The ``--set`` overrides that make this member: its grid values, then its seed."""
        return [f"{k}={v}" for k, v in self.params] + [f"seed={self.seed}"]


def expand(grid: Sequence[tuple[str, Sequence[str]]], seeds: Sequence[int]) -> list[Member]:
    """The members ``cells × seeds`` in grid order (the last grid key varies fastest, then seed).

    Ids are ``key-value_..._seedS`` built from :func:`safe_name`, unique by construction.

    Example:
        >>> [m.id for m in expand([("horizon", ["10", "20"])], [0, 1])]
        ['horizon-10_seed0', 'horizon-10_seed1', 'horizon-20_seed0', 'horizon-20_seed1']
        >>> [m.id for m in expand([], [4])]
        ['seed4']
    """
    keys = [k for k, _ in grid]
    members = []
    for values in itertools.product(*(v for _, v in grid)):
        params = tuple(zip(keys, values, strict=True))
        stem = "_".join(safe_name(f"{k}-{v}") for k, v in params)
        for seed in seeds:
            mid = f"{stem}_seed{seed}" if stem else f"seed{seed}"
            members.append(Member(mid, params, int(seed)))
    ids = [m.id for m in members]
    if len(set(ids)) != len(ids):  # pragma: no cover - the hashes make this practically impossible
        raise SweepError(f"grid: two members would share a directory name ({ids})")
    return members


def member_dir(root: Path, member: Member) -> Path:
    """``root / member.id``, checked to lie directly inside ``root``.

    Example:
        >>> from pathlib import Path
        >>> member_dir(Path("sweep"), Member("seed0", (), 0))
        PosixPath('sweep/seed0')
        >>> member_dir(Path("sweep"), Member("../seed0", (), 0))
        Traceback (most recent call last):
        ...
        safe_pilco.sweep.spec.SweepError: member '../seed0': its directory would leave sweep
    """
    path = root / member.id
    if path.resolve().parent != root.resolve():
        raise SweepError(f"member {member.id!r}: its directory would leave {root}")
    return path


# ------------------------------------------------------------------------------------ spec
@dataclass
class SweepSpec:
    """What a sweep runs; stored as ``DIR/sweep.json`` and compared on every re-run.

    Example:
        >>> spec = SweepSpec("linear-cars", [], [("horizon", ["10", "20"])], [0])
        >>> SweepSpec.from_json(spec.to_json()) == spec  # the round trip of sweep.json
        True
        >>> [m.id for m in spec.members()]
        ['horizon-10_seed0', 'horizon-20_seed0']
    """

    experiment: str
    overrides: list[str]
    grid: list[tuple[str, list[str]]]
    seeds: list[int]
    base_config: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The specification as the JSON object of ``sweep.json``."""
        return {
            "experiment": self.experiment,
            "overrides": list(self.overrides),
            "grid": [[k, list(v)] for k, v in self.grid],
            "seeds": list(self.seeds),
            "base_config": self.base_config,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SweepSpec:
        """The specification stored in ``sweep.json`` (the inverse of :meth:`to_json`)."""
        return cls(
            data["experiment"],
            list(data["overrides"]),
            [(k, list(v)) for k, v in data["grid"]],
            [int(s) for s in data["seeds"]],
            data.get("base_config", {}),
        )

    def members(self) -> list[Member]:
        """The members ``grid cells × seeds``, in :func:`expand`'s order."""
        return expand(self.grid, self.seeds)


def _without_threads(config: ExperimentConfig) -> dict[str, Any]:
    return {k: v for k, v in config.to_dict().items() if k not in ("threads", "seed")}


def make_spec(
    experiment: str,
    seeds: Sequence[int],
    grid: Sequence[tuple[str, Sequence[str]]] = (),
    overrides: Sequence[str] = (),
) -> SweepSpec:
    """Validate the base configuration (experiment + overrides) and build the spec.

    ``threads`` overrides are dropped: a sweep sets threads per worker.

    Example:
        >>> spec = make_spec("linear-cars", [0, 1], overrides=["horizon=12", "threads=4"])
        >>> spec.overrides, spec.base_config["horizon"], "threads" in spec.base_config
        (['horizon=12'], 12, False)
    """
    if not seeds:
        raise SweepError("--seeds: expected at least one seed")
    kept = [o for o in overrides if override_key(o) != "threads"]
    grid_keys = {k for k, _ in grid}
    for item in kept:
        if override_key(item) == "seed":
            raise SweepError(f"--set {item!r}: give seeds with --seeds")
        if override_key(item) in grid_keys:
            raise SweepError(f"--set {item!r}: the key is also a --grid key")
    base = load_experiment(experiment, kept)
    return SweepSpec(
        experiment, kept, [(k, list(v)) for k, v in grid], list(seeds), _without_threads(base)
    )


def spec_differences(old: SweepSpec, new: SweepSpec) -> list[str]:
    """The fields of ``sweep.json`` in which two specifications differ.

    Example:
        >>> old = SweepSpec("linear-cars", [], [], [0])
        >>> spec_differences(old, SweepSpec("linear-cars", [], [], [0, 1]))
        ['seeds']
    """
    a, b = old.to_json(), new.to_json()
    return [k for k in a if a[k] != b[k]]


def member_config(spec: SweepSpec, member: Member, threads: int) -> ExperimentConfig:
    """The member's validated configuration (raises :class:`ConfigError` naming the key).

    Example:
        >>> spec = make_spec("linear-cars", [3], grid=[("horizon", ["12"])])
        >>> config = member_config(spec, spec.members()[0], threads=1)
        >>> config.horizon, config.seed, config.threads
        (12, 3, 1)
    """
    config = load_experiment(spec.experiment, [*spec.overrides, *member.overrides()])
    return apply_overrides(config, [f"threads={threads}"])
