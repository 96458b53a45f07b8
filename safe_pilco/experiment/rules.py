"""The vocabulary of the configuration schema: rules, the one generic validator, table basics.

A table of :mod:`safe_pilco.experiment.schema` is a frozen dataclass deriving :class:`TableBase`;
each field is made by :func:`setting` with its default and a :class:`Rule` (:class:`Int`,
:class:`Real`, :class:`Choice`, :class:`Flag`, :class:`Text`, :class:`Numbers`, :class:`Matrix`,
:class:`Indices`, :class:`Table`, :class:`Tables`) or by :func:`table` for a nested table.
:func:`check_fields` (run on construction) reads the rules; :func:`from_table` builds a table from
a TOML dict with unknown keys named. Errors are :class:`FieldError` (a :class:`ConfigError`)
naming the key path.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Any, TypeVar

from ..errors import SafePilcoError

#: State, feature and action dimensions: the length of initial_state.mean (and std),
#: cost.target, each row and the number of rows of cost.weights, controller.max_action,
#: angle_dims, mpc.state_weights (rows and columns), mpc.action_weights and each list inside a
#: safety.constraints table. The largest real PILCO state has 12 dimensions (unicycle) and
#: MuJoCo's largest observation (Humanoid) 348-376; the GP has one output per dimension and its
#: moment matching one term per output pair, so more than 1000 is no real use.
MAX_DIM = 1_000


class ConfigError(SafePilcoError, ValueError):
    """An experiment configuration is invalid; the message names the key.

    Example:
        >>> issubclass(ConfigError, ValueError), issubclass(FieldError, ConfigError)
        (True, True)
    """


class FieldError(ConfigError):
    """A :class:`ConfigError` at a key path: ``str()`` is ``"key: detail"``; a table that holds
    the key re-raises it with its own name in front (:meth:`under`).

    Example:
        >>> str(FieldError("restarts", "expected an integer").under("model"))
        'model.restarts: expected an integer'
    """

    def __init__(self, key: str, detail: str) -> None:
        super().__init__(f"{key}: {detail}")
        self.key, self.detail = key, detail

    def under(self, table: str) -> FieldError:
        """The same error one table further out (``[i]`` indices join without a dot)."""
        sep = "" if self.key.startswith("[") else "."
        return FieldError(f"{table}{sep}{self.key}", self.detail)


# -------------------------------------------------------------------------------------- rules
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _finite(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int beyond float's range
        return False


def _alternatives(options: tuple[str, ...]) -> str:
    quoted = [repr(o) for o in options]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


def _check_length(items: Any, key: str, limit: int = MAX_DIM) -> None:
    if len(items) > limit:
        raise FieldError(key, f"expected at most {limit} entries, got {len(items)}")


class Rule:
    """What one field accepts: :meth:`parse` returns the value as stored (ints of float fields
    as floats, lists as tuples) or raises :class:`FieldError` naming ``key``.

    Example:
        >>> Rule().parse(1, "key")  # each kind of field overrides parse
        Traceback (most recent call last):
        ...
        NotImplementedError
    """

    def parse(self, value: Any, key: str) -> Any:
        """``value`` as stored, or :class:`FieldError` naming ``key`` when the rule refuses it."""
        raise NotImplementedError


@dataclass(frozen=True)
class Int(Rule):
    """An integer in ``[low, high]`` (``note`` explains the lowest value).

    Example:
        >>> Int(1, 10).parse(3, "horizon")
        3
        >>> Int(1, 10).parse(11, "horizon")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: horizon: expected an integer in [1, 10], got 11
    """

    low: int
    high: int
    note: str = ""

    def parse(self, value: Any, key: str) -> int:
        if not (_is_int(value) and self.low <= value <= self.high):
            raise FieldError(
                key, f"expected an integer in [{self.low}, {self.high}]{self.note}, got {value!r}"
            )
        return int(value)


@dataclass(frozen=True)
class Real(Rule):
    """A finite number within the given bounds (``gt``/``ge`` below, ``lt``/``le`` above), stored
    as a float; ``message`` is the error's text.

    Example:
        >>> rule = Real("expected a number in (0, 1]", gt=0.0, le=1.0)
        >>> rule.parse(1, "discount"), rule.accepts(0.0)
        (1.0, False)
        >>> rule.parse(float("nan"), "discount")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: discount: expected a number in (0, 1]
    """

    message: str
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def accepts(self, v: Any) -> bool:
        """Whether ``v`` is a finite number (not a bool) within the bounds."""
        return (
            _finite(v)
            and (self.gt is None or v > self.gt)
            and (self.ge is None or v >= self.ge)
            and (self.lt is None or v < self.lt)
            and (self.le is None or v <= self.le)
        )

    def parse(self, value: Any, key: str) -> float:
        if not self.accepts(value):
            raise FieldError(key, self.message)
        return float(value)


@dataclass(frozen=True)
class Choice(Rule):
    """One of the given strings.

    Example:
        >>> Choice(("rbf", "linear")).parse("rbf", "controller.type")
        'rbf'
        >>> Choice(("rbf", "linear")).parse("mlp", "controller.type")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: controller.type: expected 'rbf' or 'linear', got 'mlp'
    """

    options: tuple[str, ...]

    def parse(self, value: Any, key: str) -> str:
        if not (isinstance(value, str) and value in self.options):
            raise FieldError(key, f"expected {_alternatives(self.options)}, got {value!r}")
        return value


@dataclass(frozen=True)
class Flag(Rule):
    """``true`` or ``false``.

    Example:
        >>> Flag().parse(True, "normalize")
        True
        >>> Flag().parse(1, "normalize")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: normalize: expected true or false
    """

    def parse(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            raise FieldError(key, "expected true or false")
        return value


@dataclass(frozen=True)
class Text(Rule):
    """A string matching ``pattern`` (any non-empty string without one); ``message`` may name
    the value as ``{value!r}``.

    Example:
        >>> rule = Text("expected a gymnasium id, got {value!r}", pattern=r"[A-Za-z/]+-v[0-9]+")
        >>> rule.parse("SafePilco/LinearCars-v0", "env")
        'SafePilco/LinearCars-v0'
        >>> rule.parse("cars", "env")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: env: expected a gymnasium id, got 'cars'
    """

    message: str
    pattern: str | None = None

    def parse(self, value: Any, key: str) -> str:
        ok = isinstance(value, str) and bool(value)
        if ok and self.pattern is not None:
            ok = re.fullmatch(self.pattern, value) is not None
        if not ok:
            raise FieldError(key, self.message.format(value=value))
        return value


@dataclass(frozen=True)
class Numbers(Rule):
    """A list of finite numbers, each accepted by ``each`` when given, at most ``limit`` long;
    stored as a tuple of floats.

    Example:
        >>> Numbers("expected positive numbers", each=Real("", gt=0.0)).parse([1, 2.5], "std")
        (1.0, 2.5)
        >>> Numbers("expected at most 2 numbers", limit=2).parse([1, 2, 3], "std")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: std: expected at most 2 entries, got 3
    """

    message: str
    each: Real | None = None
    limit: int = MAX_DIM

    def parse(self, value: Any, key: str) -> tuple[float, ...]:
        if not (
            isinstance(value, list | tuple)
            and all(_finite(x) and (self.each is None or self.each.accepts(x)) for x in value)
        ):
            raise FieldError(key, self.message)
        _check_length(value, key, self.limit)
        return tuple(float(x) for x in value)


@dataclass(frozen=True)
class Matrix(Rule):
    """A list of numbers (a diagonal) or a list of rows of numbers (of equal length when
    ``equal_rows``): at most :data:`MAX_DIM` rows, each at most as long. Stored as a tuple of
    floats or a tuple of tuples.

    Example:
        >>> Matrix("expected a matrix").parse([1, 2], "weights")  # a diagonal
        (1.0, 2.0)
        >>> Matrix("expected a matrix").parse([[1, 0], [0, 2]], "weights")
        ((1.0, 0.0), (0.0, 2.0))
        >>> Matrix("expected rows of equal length", equal_rows=True).parse([[1], [1, 2]], "weights")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: weights: expected rows of equal length
    """

    message: str
    equal_rows: bool = False

    def parse(self, value: Any, key: str) -> tuple[Any, ...]:
        rows = isinstance(value, list | tuple) and all(
            isinstance(r, list | tuple) and all(_finite(x) for x in r) for r in value
        )
        if rows and self.equal_rows:
            rows = len({len(r) for r in value}) <= 1
        diagonal = isinstance(value, list | tuple) and all(_finite(x) for x in value)
        if not (diagonal or rows):
            raise FieldError(key, self.message)
        _check_length(value, key)
        if diagonal:
            return tuple(float(x) for x in value)
        for i, row in enumerate(value):
            _check_length(row, f"{key}[{i}]")
        return tuple(tuple(float(x) for x in row) for row in value)


@dataclass(frozen=True)
class Indices(Rule):
    """A list of non-negative integers (state indices), at most :data:`MAX_DIM` long.

    Example:
        >>> Indices("expected state indices").parse([0, 2], "angle_dims")
        (0, 2)
        >>> Indices("expected state indices").parse([-1], "angle_dims")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: angle_dims: expected state indices
    """

    message: str

    def parse(self, value: Any, key: str) -> tuple[int, ...]:
        if not (isinstance(value, list | tuple) and all(_is_int(a) and a >= 0 for a in value)):
            raise FieldError(key, self.message)
        _check_length(value, key)
        return tuple(int(a) for a in value)


@dataclass(frozen=True)
class Table(Rule):
    """A free-form table (keyword arguments), kept as a deep-copied dict.

    Example:
        >>> given = {"lr": [1, 2]}
        >>> kept = Table().parse(given, "options")
        >>> kept == given, kept["lr"] is given["lr"]  # a deep copy
        (True, False)
    """

    def parse(self, value: Any, key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise FieldError(key, "expected a table")
        return copy.deepcopy(value)


@dataclass(frozen=True)
class Tables(Rule):
    """A list of at most ``limit`` tables, each with a ``type`` among ``types`` and every list
    inside at most :data:`MAX_DIM` long (the rest of a table is checked where it is built, with
    errors naming ``key[i].field``). Stored as a tuple of deep-copied dicts.

    Example:
        >>> rule = Tables(("box", "ellipsoid"), limit=4)
        >>> rule.parse([{"type": "box", "low": [0]}], "safety.constraints")
        ({'type': 'box', 'low': [0]},)
        >>> rule.parse([{"type": "ball"}], "safety.constraints")
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: safety.constraints[0].type: expected a table with type 'box' or 'ellipsoid'
    """

    types: tuple[str, ...]
    limit: int

    def parse(self, value: Any, key: str) -> tuple[dict[str, Any], ...]:
        if not isinstance(value, list | tuple):
            raise FieldError(key, f"expected a list of constraint tables, got {value!r}")
        _check_length(value, key, self.limit)
        for i, spec in enumerate(value):
            if not (isinstance(spec, dict) and spec.get("type") in self.types):
                raise FieldError(
                    f"{key}[{i}].type", f"expected a table with type {_alternatives(self.types)}"
                )
            for name, item in spec.items():
                if isinstance(item, list):
                    _check_length(item, f"{key}[{i}].{name}")
        return tuple(copy.deepcopy(dict(spec)) for spec in value)


def setting(default: Any, rule: Rule) -> Any:
    """A dataclass field with its default (lists become tuples, a dict is copied per instance)
    and its :class:`Rule`.

    Example:
        >>> @dataclass(frozen=True)
        ... class Example(TableBase):
        ...     horizon: int = setting(30, Int(1, 100))
        ...     target: tuple = setting([0, 1], Numbers("expected numbers"))
        >>> Example().target, Example(horizon=5).to_dict()  # lists stored as tuples, given as lists
        ((0.0, 1.0), {'horizon': 5, 'target': [0.0, 1.0]})
    """
    if isinstance(default, list):
        default = tuple(default)
    if isinstance(default, dict):
        return field(default_factory=lambda: copy.deepcopy(default), metadata={"rule": rule})
    return field(default=default, metadata={"rule": rule})


def table(factory: type) -> Any:
    """A dataclass field holding a nested table (its defaults by default).

    Example:
        >>> @dataclass(frozen=True)
        ... class Inner(TableBase):
        ...     n: int = setting(2, Int(1, 9))
        >>> @dataclass(frozen=True)
        ... class Outer(TableBase):
        ...     inner: Inner = table(Inner)
        >>> Outer().to_dict()
        {'inner': {'n': 2}}
    """
    return field(default_factory=factory, metadata={"table": factory})


# ------------------------------------------------------------------- the one generic validator
def check_fields(instance: Any) -> None:
    """Validate and normalise every field of a table by its rule (nested tables must be
    instances of their type); then the table's checks across fields. :class:`FieldError` names
    the key relative to the table.

    Example:
        >>> @dataclass(frozen=True)
        ... class Example(TableBase):
        ...     rate: float = setting(1, Real("expected a positive number", gt=0.0))
        >>> Example().rate  # normalised to a float on construction (check_fields)
        1.0
        >>> Example(rate=-1.0)
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: rate: expected a positive number
    """
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        if "table" in f.metadata:
            if not isinstance(value, f.metadata["table"]):
                raise FieldError(f.name, f"expected a table, got {value!r}")
            continue
        object.__setattr__(instance, f.name, f.metadata["rule"].parse(value, f.name))
    instance._check_across()


T = TypeVar("T")


def from_table(cls: type[T], table: Any) -> T:
    """An instance of the table type ``cls`` from a (TOML) dict: missing keys take their
    defaults, unknown keys and invalid values are a :class:`FieldError` naming the key.

    Example:
        >>> from safe_pilco.experiment.schema import ModelConfig
        >>> from_table(ModelConfig, {"restarts": 3}).restarts
        3
        >>> from_table(ModelConfig, {"restart": 3})
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: restart: unknown configuration key (known: inducing, max_data, maxiter, noise_floor, restarts, sparse_above, type)
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in table:
        if key not in fields:
            raise FieldError(
                str(key), f"unknown configuration key (known: {', '.join(sorted(fields))})"
            )
    values: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in table:
            continue
        value = table[name]
        if "table" in f.metadata:
            if not isinstance(value, dict):
                raise FieldError(name, f"expected a table, got {value!r}")
            try:
                value = from_table(f.metadata["table"], value)
            except FieldError as exc:
                raise exc.under(name) from None
        values[name] = value
    return cls(**values)


def plain(value: Any) -> Any:
    """Tuples as lists, dicts deep-copied: the TOML form of a stored value.

    Example:
        >>> plain(((1.0, 2.0), {"a": (3,)}))
        [[1.0, 2.0], {'a': [3]}]
    """
    if isinstance(value, tuple | list):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


class TableBase:
    """What every table type of the schema shares: validation on construction (by
    :func:`check_fields`), ``to_dict``.

    Example:
        >>> from safe_pilco.experiment.schema import PolicyConfig
        >>> PolicyConfig(maxiter=10).maxiter, isinstance(PolicyConfig(), TableBase)
        (10, True)
    """

    def __post_init__(self) -> None:
        check_fields(self)

    def _check_across(self) -> None:
        """Checks across this table's fields (none by default)."""

    def to_dict(self) -> dict[str, Any]:
        """The table as nested dicts and lists (what TOML reads back into it).

        Example:
            >>> from safe_pilco.experiment.schema import PolicyConfig
            >>> PolicyConfig().to_dict()
            {'maxiter': 50, 'restarts': 1, 'initial_restarts': 2}
        """
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            out[f.name] = value.to_dict() if "table" in f.metadata else plain(value)
        return out
