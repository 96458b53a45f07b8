"""The experiment configuration schema, written once as frozen dataclasses.

Each TOML table is a frozen dataclass (:class:`ExperimentConfig` with :class:`ControllerConfig`,
:class:`CostConfig`, :class:`ModelConfig`, ...). Every field carries its default and a rule of
:mod:`safe_pilco.experiment.rules` in its metadata (:class:`~safe_pilco.experiment.rules.Int`
with its bounds, :class:`~safe_pilco.experiment.rules.Real`, ...); one generic validator
(:func:`~safe_pilco.experiment.rules.check_fields`, run by every table's ``__post_init__``) reads
them, so an instance is valid whichever way it was made. From the same fields come the defaults
(:data:`DEFAULTS`), :func:`~safe_pilco.experiment.rules.from_table` (a TOML table, unknown keys
named), ``to_dict`` (TOML output and comparisons) and :data:`INT_BOUNDS`. Checks across fields
(the data caps, ``initial_state.std`` as long as the mean, constraints needed by
``safety.enabled``) are each table's ``_check_across``. Errors are :class:`ConfigError` naming
the key path.

Every size that multiplies work or memory has an upper bound (the integer bounds, the list
bounds :data:`MAX_DIM` and :data:`MAX_CONSTRAINTS`, and the totals :data:`MAX_TRANSITIONS`,
:data:`MAX_MODEL_DATA` and :data:`MAX_EXACT_DATA`), generous for every real PILCO use but low
enough that a typo such as ``horizon = 1000000000`` is a :class:`ConfigError` instead of a run
that grows its memory without end.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .rules import (
    MAX_DIM,
    Choice,
    ConfigError,
    FieldError,
    Flag,
    Indices,
    Int,
    Matrix,
    Numbers,
    Real,
    Table,
    TableBase,
    Tables,
    Text,
    from_table,
    plain,
    setting,
    table,
)

# ------------------------------------------------------------------------------------- bounds
# Upper bounds on the sizes that multiply work or memory. Each is generous for every real PILCO
# use: pilco-matlab's largest scenario (cart-double-pendulum) has horizon 100 at dt = 0.05,
# 200 RBF centres and a FITC GP with 400 inducing inputs; MuJoCo tasks run ~1000 steps.

#: safety.constraints: each adds a violation probability per predicted step; Safe-PILCO's
#: examples use one or two.
MAX_CONSTRAINTS = 100
#: horizon × (random_rollouts + iterations), every transition the run records (rejected
#: iterations record none): all are kept in memory, in data.npz and in episodes/. A MuJoCo-scale
#: PILCO run (horizon 1000, 100 episodes) is 1e5; 1e6 transitions of a 20-dimensional state are
#: ~0.4 GB of arrays.
MAX_TRANSITIONS = 1_000_000
#: The most data a sparse GP (model.type "sparse", or "auto" above sparse_above) is fitted to:
#: model.max_data, or every transition when model.max_data = 0. FITC holds (outputs, M, n)
#: matrices: at n = 1e5 and M = 300 that is 240 MB per output and matrix. Also the upper bound of
#: model.max_data itself.
MAX_MODEL_DATA = 100_000
#: The most data the exact GP (model.type "exact") is fitted to, and the upper bound of
#: model.sparse_above (so "auto" never fits an exact GP to more): its (n, n) kernel matrices take
#: 800 MB per output at n = 1e4 and a rollout's prediction time grows as n² (3.9 s at n = 3000 on
#: the CI machine, docs/performance.md, so ~45 s at 1e4, per evaluation of the policy search).
MAX_EXACT_DATA = 10_000
#: TOML's largest integer: the bound of the integer keys that multiply no work or memory,
#: ``seed`` (only hashed into the generators' seeds) and ``success.steps`` (only compared with an
#: episode's length; more than the horizon can never be met, which is the user's choice), so
#: that the run's config.toml stays valid TOML.
TOML_INT_MAX = 2**63 - 1


# -------------------------------------------------------------------------------------- tables
# Integer bounds, with why each upper bound: see the comment at each field.


@dataclass(frozen=True)
class InitialStateConfig(TableBase):
    """``[initial_state]``: the Gaussian of the first state (raw units).

    Example:
        >>> InitialStateConfig(mean=[0.0, 1.0], std=[0.1, 0.1]).std
        (0.1, 0.1)
    """

    mean: tuple[float, ...] = setting([], Numbers("expected a list of numbers"))
    std: tuple[float, ...] = setting(
        [],
        Numbers(
            "expected a list of non-negative numbers as long as initial_state.mean",
            each=Real("", ge=0),
        ),
    )

    def _check_across(self) -> None:
        if len(self.std) != len(self.mean):
            raise FieldError(
                "std", "expected a list of non-negative numbers as long as initial_state.mean"
            )


@dataclass(frozen=True)
class ControllerConfig(TableBase):
    """``[controller]``: the policy's form.

    Example:
        >>> ControllerConfig(type="linear").num_basis
        10
    """

    type: str = setting("rbf", Choice(("rbf", "linear")))
    # 5× pilco-matlab's largest RBF controller (200); its moment matching costs O(N²) per step
    num_basis: int = setting(10, Int(1, 1_000))
    max_action: tuple[float, ...] = setting(
        [],
        Numbers(
            "expected a list of positive numbers (empty: the environment's action bounds)",
            each=Real("", gt=0),
        ),
    )
    squash: str = setting("sin", Choice(("sin", "sat")))


@dataclass(frozen=True)
class CostConfig(TableBase):
    """``[cost]``: the immediate cost, on the state or on its features.

    Example:
        >>> CostConfig(target=[1.0], weights=[[2]]).weights
        ((2.0,),)
    """

    type: str = setting("saturating", Choice(("saturating", "quadratic")))
    on: str = setting("state", Choice(("state", "features")))
    target: tuple[float, ...] = setting([], Numbers("expected a list of numbers"))
    weights: tuple[Any, ...] = setting(
        [],
        Matrix(
            "expected a list of numbers (diagonal) or a list of rows of equal length",
            equal_rows=True,
        ),
    )


@dataclass(frozen=True)
class ModelConfig(TableBase):
    """``[model]``: the GP dynamics model and its fit.

    ``type`` is "exact" (MGPR), "sparse" (FITC SparseMGPR with ``inducing`` points), or "auto":
    sparse once the data exceed ``sparse_above`` transitions.

    Example:
        >>> ModelConfig(type="sparse").inducing
        300
    """

    # each restart is a whole fit; PILCO uses 1-2
    restarts: int = setting(2, Int(1, 100))
    # optimiser iterations (work only); pilco-matlab trains the GP with 300-500 line searches
    maxiter: int = setting(100, Int(1, 100_000))
    noise_floor: float = setting(1e-6, Real("expected a number >= 0", ge=0))
    max_data: int = setting(0, Int(0, MAX_MODEL_DATA, " (0: no limit)"))
    type: str = setting("auto", Choice(("auto", "exact", "sparse")))
    # 5× pilco-matlab's 400; the sparse GP's prediction with M inducing inputs costs the exact
    # GP's at n = M, so this stays well below MAX_EXACT_DATA
    inducing: int = setting(300, Int(1, 2_000))
    sparse_above: int = setting(1000, Int(0, MAX_EXACT_DATA))


@dataclass(frozen=True)
class PolicyConfig(TableBase):
    """``[policy]``: the policy search (restarts one after the other: work grows with them).

    Example:
        >>> PolicyConfig(maxiter=7).restarts
        1
    """

    # optimiser iterations (work only); pilco-matlab's policy search uses 150-300 line searches
    maxiter: int = setting(50, Int(1, 100_000))
    # PILCO uses 1-3
    restarts: int = setting(1, Int(1, 100))
    initial_restarts: int = setting(2, Int(1, 100))


@dataclass(frozen=True)
class SuccessConfig(TableBase):
    """``[success]``: when an episode counts as solved.

    Example:
        >>> SuccessConfig(type="final_cost", steps=5).threshold
        0.2
    """

    type: str = setting("terminated", Choice(("terminated", "final_cost", "no_termination")))
    steps: int = setting(10, Int(1, TOML_INT_MAX))
    threshold: float = setting(0.2, Real("expected a finite number"))


@dataclass(frozen=True)
class SafetyConfig(TableBase):
    """``[safety]``: Safe-PILCO's constraints (g(x) <= 0 safe, raw state units) and its
    accept/reject rule. Each constraint is a validated table: ``{type = "box", low = [...],
    high = [...], dims = [...], safe_inside = true}``, ``{type = "halfspace", a = [...], b = 0.0}``
    or ``{type = "circle", center = [...], radius = 1.0, dims = [...]}``; its fields are checked
    where it is built (:func:`safe_pilco.experiment.builders.build_constraints`).

    ``verify = "samples"`` adds sampled verification to the rule (with ``enabled``; see
    docs/safety-verification.md): a candidate is run only when the Clopper–Pearson upper bound
    (at ``verify_confidence``) of the violation rate of ``verify_samples`` trajectories drawn
    from the exact GP posterior is below ``threshold`` too. ``monitor`` watches every learned
    episode (:mod:`safe_pilco.safety.monitor`): the squared Mahalanobis distance of the realised
    state from the predicted Gaussian on ``monitor_dims`` (empty: the constrained coordinates)
    against the χ² quantile at ``monitor_confidence``; on leaving that tube it does what it
    says: ``"record"``, ``"zero"`` (zero action), ``"filter"`` (the ``[filter]`` safety filter),
    ``"controller"`` (``u = clip(-monitor_gain (x - monitor_reference))``) or ``"stop"``.

    Example:
        >>> SafetyConfig(enabled=True, constraints=[{"type": "halfspace", "a": [1.0], "b": 0.0}]).penalty
        1.0
        >>> SafetyConfig(enabled=True)
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: constraints: expected at least one constraint when safety.enabled
    """

    enabled: bool = setting(False, Flag())
    constraints: tuple[dict[str, Any], ...] = setting(
        [], Tables(("box", "halfspace", "circle"), MAX_CONSTRAINTS)
    )
    threshold: float = setting(0.05, Real("expected 0 < ε < 1", gt=0, lt=1))
    penalty: float = setting(1.0, Real("expected λ > 0", gt=0))
    aggregation: str = setting("union", Choice(("union", "independent", "max")))
    # each attempt is a policy search; the default is 5
    max_attempts: int = setting(5, Int(1, 100))
    increase: float = setting(1.5, Real("expected > 1", gt=1))
    decrease: float = setting(0.75, Real("expected in (0, 1]", gt=0, le=1))
    relax_below: float = setting(0.25, Real("expected in (0, 1]", gt=0, le=1))
    verify: str = setting("none", Choice(("none", "samples")))
    # trajectories per check: the sampler holds S·D·J·(E + 2) doubles (J = 256 features), e.g.
    # 4 GB at S = 1e5, D = 4, E = 5; a zero-violation bound at S = 1e5 is already 3e-5
    verify_samples: int = setting(1000, Int(1, 100_000))
    verify_confidence: float = setting(0.95, Real("expected 0 < confidence < 1", gt=0, lt=1))
    monitor: str = setting("off", Choice(("off", "record", "zero", "filter", "controller", "stop")))
    monitor_confidence: float = setting(0.999, Real("expected 0 < confidence < 1", gt=0, lt=1))
    monitor_dims: tuple[int, ...] = setting(
        [], Indices("expected a list of state indices (empty: the constrained coordinates)")
    )
    monitor_gain: tuple[Any, ...] = setting(
        [],
        Matrix(
            "expected a list of rows of numbers, one row per action (the gain K of "
            "u = -K (x - monitor_reference))",
            equal_rows=True,
        ),
    )
    monitor_reference: tuple[float, ...] = setting(
        [], Numbers("expected a list of numbers, one per state coordinate (empty: zeros)")
    )

    def _check_across(self) -> None:
        if self.enabled and not self.constraints:
            raise FieldError("constraints", "expected at least one constraint when safety.enabled")
        if self.monitor != "off" and not (self.monitor_dims or self.constraints):
            raise FieldError(
                "monitor_dims",
                "expected state indices to monitor: without constraints there are no "
                "constrained coordinates to default to",
            )
        if self.monitor == "controller" and not self.monitor_gain:
            raise FieldError(
                "monitor_gain",
                "expected the backup controller's gain (one row per action) when "
                "safety.monitor = 'controller'",
            )
        if self.monitor_gain and not isinstance(self.monitor_gain[0], tuple):
            raise FieldError(
                "monitor_gain", "expected a list of rows of numbers, one row per action"
            )


@dataclass(frozen=True)
class FilterConfig(TableBase):
    """``[filter]``: the run-time safety filter (:mod:`safe_pilco.safety.filter`) on the
    safety.constraints: every learned episode's actions pass through it once a model exists;
    with ``explore`` the random rollouts after the first are filtered too, by a GP fitted on
    the random episodes so far.

    Example:
        >>> FilterConfig(enabled=True, horizon=3).confidence
        0.95
    """

    enabled: bool = setting(False, Flag())
    confidence: float = setting(0.95, Real("expected 0 < 1-δ < 1", gt=0, lt=1))
    # look-ahead of the safety filter, solved at every step: work per episode ∝ horizon × this
    horizon: int = setting(1, Int(1, 1_000))
    slack_penalty: float = setting(1e4, Real("expected > 0", gt=0))
    explore: bool = setting(False, Flag())


@dataclass(frozen=True)
class MPCConfig(TableBase):
    """``[mpc]``: chance-constrained GP-MPC (:mod:`safe_pilco.safety.mpc`) instead of policy
    search in learned episodes: tracks cost.target; empty ``state_weights`` take cost.weights,
    empty ``action_weights`` 0.01.

    Example:
        >>> MPCConfig(enabled=True, action_weights=[0.05]).action_weights
        (0.05,)
    """

    enabled: bool = setting(False, Flag())
    # GP-MPC look-ahead, solved at every step; the GP-MPC literature uses 10-50
    horizon: int = setting(10, Int(1, 1_000))
    # optimiser iterations per MPC step (work only); the default is 3
    iterations: int = setting(3, Int(1, 1_000))
    confidence: float = setting(0.95, Real("expected 0 < 1-δ < 1", gt=0, lt=1))
    state_weights: tuple[Any, ...] = setting(
        [],
        Matrix("expected a list of numbers (diagonal) or a list of rows (empty: cost.weights)"),
    )
    action_weights: tuple[float, ...] = setting(
        [],
        Numbers(
            "expected a list of positive numbers (empty: 0.01 per action)", each=Real("", gt=0)
        ),
    )
    terminal_weight: float = setting(1.0, Real("expected >= 0", ge=0))
    slack_penalty: float = setting(1e4, Real("expected > 0", gt=0))


#: A run name: it becomes a folder name under ``runs/``, so no separators and no leading dot.
NAME_PATTERN = r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}"


@dataclass(frozen=True)
class ExperimentConfig(TableBase):
    """One experiment: the top-level keys and every table, validated on construction.

    Example:
        >>> config = ExperimentConfig(env="SafePilco/LinearCars-v0", horizon=25)
        >>> config.horizon, config.model.restarts, config.safety.enabled
        (25, 2, False)
        >>> ExperimentConfig(env="SafePilco/LinearCars-v0", horizon=0)
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.FieldError: horizon: expected an integer in [1, 10000], got 0
    """

    name: str = setting(
        "custom",
        Text(
            "expected a plain name of letters, digits, '.', '_' and '-' that does not start "
            "with '.' (it names the run directory; no path separators), got {value!r}",
            NAME_PATTERN,
        ),
    )
    env: str = setting("", Text("expected an environment id"))
    env_kwargs: dict[str, Any] = setting({}, Table())
    # only hashed into the generators' seeds
    seed: int = setting(0, Int(0, TOML_INT_MAX))
    # MuJoCo's 1000-step episodes ×10 (pilco-matlab's longest: 100); memory of a rollout's
    # propagation grows with it, the total data too (MAX_TRANSITIONS)
    horizon: int = setting(40, Int(1, 10_000))
    # action repeat: environment steps per decision (work only; the state is recorded once per
    # decision). The built-ins use <= 5 and MuJoCo's frame skips 1-5; 1000 allows e.g. a 1 ms
    # simulator step under a 1 s decision.
    subs: int = setting(1, Int(1, 1_000))
    # PILCO uses 1-5 random episodes; the total data is capped by MAX_TRANSITIONS as well
    random_rollouts: int = setting(1, Int(1, 1_000))
    # pilco-matlab learns in 15-20 episodes; each iteration is a policy search of minutes, so
    # 1000 is weeks of work. The total data is capped by MAX_TRANSITIONS as well.
    iterations: int = setting(5, Int(0, 1_000))
    normalize: bool = setting(False, Flag())
    angle_dims: tuple[int, ...] = setting([], Indices("expected a list of state indices"))
    initial_state: InitialStateConfig = table(InitialStateConfig)
    controller: ControllerConfig = table(ControllerConfig)
    cost: CostConfig = table(CostConfig)
    model: ModelConfig = table(ModelConfig)
    policy: PolicyConfig = table(PolicyConfig)
    success: SuccessConfig = table(SuccessConfig)
    safety: SafetyConfig = table(SafetyConfig)
    filter: FilterConfig = table(FilterConfig)
    mpc: MPCConfig = table(MPCConfig)
    # torch intra-op threads: more than any machine's hardware threads (2 × 192 cores × 2 = 768)
    threads: int = setting(2, Int(1, 1_024))

    @property
    def total_episodes(self) -> int:
        """Random rollouts plus iterations: the episodes of a finished run."""
        return self.random_rollouts + self.iterations

    def _check_across(self) -> None:
        for name in ("filter", "mpc"):
            if getattr(self, name).enabled and not self.safety.constraints:
                raise FieldError(
                    "safety.constraints", f"expected at least one constraint when {name}.enabled"
                )
        if self.mpc.enabled and self.cost.on != "state":
            raise FieldError(
                "mpc.enabled", "GP-MPC tracks cost.target on the state: expected cost.on = 'state'"
            )
        self._check_data_size()
        self._check_safety_layers()

    def _check_safety_layers(self) -> None:
        """``safety.verify`` and ``safety.monitor`` against the rest of the configuration."""
        safety = self.safety
        if safety.monitor != "off" and self.mpc.enabled:
            raise FieldError(
                "safety.monitor",
                "the monitor compares a policy's episode with its predicted trajectory; GP-MPC "
                "episodes (mpc.enabled) have none: expected 'off'",
            )
        if safety.monitor == "filter" and self.filter.enabled:
            raise FieldError(
                "safety.monitor",
                "'filter' hands over to the [filter] safety filter, which filter.enabled already "
                "applies at every step: expected another action, or filter.enabled = false",
            )
        if safety.monitor == "filter" and not safety.constraints:
            raise FieldError(
                "safety.constraints",
                "expected at least one constraint when safety.monitor = 'filter'",
            )
        if safety.verify != "samples" or not safety.enabled or self.mpc.enabled:
            return
        total = self.horizon * (self.random_rollouts + self.iterations)
        n = min(self.model.max_data, total) if self.model.max_data else total
        kind = self.model.type
        if kind == "sparse" or (kind == "auto" and n > self.model.sparse_above):
            why = (
                "model.type = 'sparse'"
                if kind == "sparse"
                else f"model.type = 'auto' turns sparse above model.sparse_above = "
                f"{self.model.sparse_above} transitions and the GP may be fitted to {n}"
            )
            raise FieldError(
                "safety.verify",
                f"'samples' draws functions from the exact GP posterior, but {why}: expected "
                "model.type = 'exact' (or a larger model.sparse_above, or a smaller "
                "model.max_data), or safety.verify = 'none'",
            )

    def _check_data_size(self) -> None:
        """Bound the data the run records and the GP is fitted to (not any one key's bound).

        The run records ``horizon × (random_rollouts + iterations)`` transitions (``subs``
        repeats an action without recording more); with ``model.max_data = 0`` the GP is fitted
        to all of them, so its memory grows with every episode. The total is capped by
        :data:`MAX_TRANSITIONS`; the GP's data, ``min(model.max_data, total)`` or the total when
        ``model.max_data = 0``, by :data:`MAX_EXACT_DATA` for the exact GP and
        :data:`MAX_MODEL_DATA` for the sparse one (``"auto"`` is sparse above
        ``model.sparse_above <= MAX_EXACT_DATA``). A longer run with an unlimited GP is rejected
        with the fix named (set ``model.max_data``, or use the sparse GP), rather than accepted
        to run out of memory hours later.
        """
        horizon, random, iterations = self.horizon, self.random_rollouts, self.iterations
        total = horizon * (random + iterations)
        product = (
            f"horizon × (random_rollouts + iterations) = {horizon} × ({random} + {iterations})"
        )
        if total > MAX_TRANSITIONS:
            raise FieldError(
                "horizon × (random_rollouts + iterations)",
                f"{horizon} × ({random} + {iterations}) = {total} transitions, expected at most "
                f"{MAX_TRANSITIONS} (every transition is kept in memory and in data.npz)",
            )
        max_data = self.model.max_data
        n = min(max_data, total) if max_data else total
        exact = self.model.type == "exact"
        limit = MAX_EXACT_DATA if exact else MAX_MODEL_DATA
        if n > limit:
            kind = (
                "the exact GP (model.type = 'exact'), whose n × n kernel matrices grow as n²,"
                if exact
                else "the sparse GP"
            )
            other = " or use model.type = 'auto' or 'sparse'" if exact else ""
            allowed = "0 (no limit)" if not max_data else str(max_data)
            raise FieldError(
                "model.max_data",
                f"{kind} would be fitted to {n} transitions ({product} = {total}, "
                f"model.max_data = {allowed}), expected at most {limit}: set model.max_data to "
                f"at most {limit}{other}",
            )


# ------------------------------------------------------------------ derived from the schema
def _defaults(cls: type) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if "table" in f.metadata:
            out[f.name] = _defaults(f.metadata["table"])
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = plain(f.default_factory())
        else:
            out[f.name] = plain(f.default)
    return out


def _int_bounds(cls: type, prefix: str = "") -> dict[str, tuple[int, int, str]]:
    out: dict[str, tuple[int, int, str]] = {}
    for f in dataclasses.fields(cls):
        if "table" in f.metadata:
            out.update(_int_bounds(f.metadata["table"], f"{prefix}{f.name}."))
        elif isinstance(f.metadata["rule"], Int):
            rule = f.metadata["rule"]
            out[f"{prefix}{f.name}"] = (rule.low, rule.high, rule.note)
    return out


#: Every key with its default, as nested dicts (``env`` has none: its default "" is invalid).
DEFAULTS: Mapping[str, Any] = _defaults(ExperimentConfig)
#: The integer keys: (lowest, highest, note on the lowest), read from the schema's rules.
INT_BOUNDS: Mapping[str, tuple[int, int, str]] = _int_bounds(ExperimentConfig)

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
    "FieldError",
    "FilterConfig",
    "InitialStateConfig",
    "MPCConfig",
    "ModelConfig",
    "PolicyConfig",
    "SafetyConfig",
    "SuccessConfig",
    "from_table",
]
