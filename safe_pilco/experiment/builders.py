"""Factories from an experiment configuration to the objects of the algorithm.

Every object the learning loop uses is built here from the validated configuration
(:mod:`safe_pilco.experiment.config`), so that the loop itself is only the composition:
environment → data → dynamics model → PILCO problem (controller, cost, initial state) →
Safe-PILCO rule. Configuration errors found while building (a size that does not fit the
environment) raise :class:`~safe_pilco.experiment.config.ConfigError` naming the key.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from ..models import MGPR, SparseMGPR
from ..pilco import PILCO
from ..policy.controllers import Controller, LinearController, RBFController
from ..policy.costs import Cost, FeatureCost, NormalizedCost, QuadraticCost, SaturatingCost
from ..policy.features import StateFeatures, select
from ..safety.constraints import BoxConstraint, Constraint, EllipsoidObstacle, HalfspaceConstraint
from ..safety.monitor import LinearBackup, constrained_dims
from ..safety.risk import RiskEstimator
from ..safety.safe_pilco import SafePILCO
from ..safety.sampling import SampledVerifier
from ..transforms import StateNormalizer
from .config import ConfigError, ExperimentConfig
from .rollout import Episode


def make_env(config: ExperimentConfig) -> gym.Env:
    """The configured gymnasium environment (the project's environments are registered first).

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> env = make_env(load_experiment("linear-cars"))
        >>> type(env.unwrapped).__name__, env.observation_space.shape, env.action_space.shape
        ('LinearCarsEnv', (4,), (1,))
        >>> make_env(load_experiment("linear-cars", ["env=SafePilco/Nope-v0"]))
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.ConfigError: env: cannot make 'SafePilco/Nope-v0': Environment `Nope` doesn't exist in namespace SafePilco.
    """
    import safe_pilco_envs  # noqa: F401  (registers the SafePilco/ environments)

    try:
        return gym.make(config.env, **config.env_kwargs)
    except gym.error.Error as exc:
        raise ConfigError(f"env: cannot make {config.env!r}: {exc}") from exc
    except TypeError as exc:
        raise ConfigError(f"env_kwargs: rejected by {config.env!r}: {exc}") from exc


def build_cost(config: ExperimentConfig, features: StateFeatures) -> Cost:
    """The configured cost on the raw state (possibly through the sin/cos features).

    Example:
        >>> import torch
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.policy.features import StateFeatures
        >>> config = load_experiment("linear-cars")  # saturating, target x1 = 6, weight 1/16 on x1
        >>> cost = build_cost(config, StateFeatures.identity(4))
        >>> x = torch.tensor([[6.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        >>> torch.allclose(cost.value(x), 1 - torch.exp(torch.tensor([0.0, -0.5], dtype=torch.float64)))
        True
        >>> build_cost(load_experiment("linear-cars", ["cost.target=[1.0]"]), StateFeatures.identity(4))
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.ConfigError: cost.target: expected 4 numbers for cost.on = 'state', got 1
    """
    spec = config.cost
    dim = features.feature_dim if spec.on == "features" else features.state_dim
    target = torch.tensor(spec.target, dtype=torch.float64)
    weights = torch.tensor(spec.weights, dtype=torch.float64)
    if target.shape != (dim,):
        raise ConfigError(
            f"cost.target: expected {dim} numbers for cost.on = {spec.on!r}, got {len(spec.target)}"
        )
    if weights.shape not in ((dim,), (dim, dim)):
        raise ConfigError(
            f"cost.weights: expected {dim} numbers or a {dim}x{dim} matrix, got shape {tuple(weights.shape)}"
        )
    try:
        base: Cost = (SaturatingCost if spec.type == "saturating" else QuadraticCost)(
            target, weights
        )
    except ValueError as exc:
        raise ConfigError(f"cost.weights: {exc}") from exc
    return FeatureCost(base, features) if spec.on == "features" else base


def build_constraints(config: ExperimentConfig, state_dim: int) -> list[Constraint]:
    """The configured constraints (raw state units), checked against the state dimension.

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars")
        >>> build_constraints(config, 4)
        [BoxConstraint(low=[-1.0, -1.0], high=[1.0, 1.0], dims=[0, 2], safe_inside=False, method='exact')]
        >>> build_constraints(config, 2)
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.ConfigError: safety.constraints[0].dims: expected indices in [0, 2), got [0, 2]
    """
    out: list[Constraint] = []
    for i, spec in enumerate(config.safety.constraints):
        key = f"safety.constraints[{i}]"
        try:
            kind = spec["type"]
            if kind == "box":
                c: Constraint = BoxConstraint(
                    spec["low"],
                    spec["high"],
                    spec["dims"],
                    safe_inside=spec.get("safe_inside", True),
                )
                dims = list(spec["dims"])
            elif kind == "halfspace":
                c = HalfspaceConstraint(spec["a"], float(spec["b"]))
                dims = list(range(len(spec["a"])))
                if len(spec["a"]) != state_dim:
                    raise ValueError(f"a: expected {state_dim} numbers, got {len(spec['a'])}")
            else:
                c = EllipsoidObstacle.circle(spec["center"], float(spec["radius"]), spec["dims"])
                dims = list(spec["dims"])
        except KeyError as exc:
            raise ConfigError(f"{key}: missing key {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{key}: {exc}") from exc
        if any(not 0 <= d < state_dim for d in dims):
            raise ConfigError(f"{key}.dims: expected indices in [0, {state_dim}), got {dims}")
        out.append(c)
    return out


def build_normalizer(
    config: ExperimentConfig, episodes: Sequence[Episode], state_dim: int
) -> StateNormalizer:
    """The state normaliser: fitted to the episodes' states when ``normalize``, else identity.

    Example:
        >>> import numpy as np, torch
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.experiment.rollout import Episode
        >>> ep = Episode(np.array([[0.0], [2.0]]), np.zeros((1, 1)), np.zeros(1), None, np.zeros(1, bool), False)
        >>> x = torch.tensor([2.0], dtype=torch.float64)
        >>> build_normalizer(load_experiment("linear-cars"), [ep], 1).normalize(x).tolist()  # normalize = false
        [2.0]
        >>> fitted = build_normalizer(load_experiment("linear-cars", ["normalize=true"]), [ep], 1)
        >>> bool(fitted.normalize(x) > 0), bool(fitted.normalize(torch.tensor([1.0], dtype=torch.float64)) == 0)
        (True, True)
    """
    if not config.normalize:
        return StateNormalizer.identity(state_dim)
    states = np.concatenate([e.states for e in episodes])
    return StateNormalizer.from_data(states, config.angle_dims)


def build_controller(
    config: ExperimentConfig,
    features: StateFeatures,
    normalizer: StateNormalizer,
    initial_mean: Tensor,
    initial_cov: Tensor,
    max_action: Tensor,
    seed: int,
) -> Controller:
    """The configured controller on the policy inputs; an RBF network's centres are drawn from
    the normalised initial state distribution (``initial_mean: (D,)``, ``initial_cov: (D, D)``).

    Example:
        >>> import torch
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.policy.features import StateFeatures
        >>> from safe_pilco.transforms import StateNormalizer
        >>> m0, S0 = torch.zeros(4, dtype=torch.float64), 0.01 * torch.eye(4, dtype=torch.float64)
        >>> u_max = torch.tensor([0.4], dtype=torch.float64)
        >>> args = (StateFeatures.identity(4), StateNormalizer.identity(4), m0, S0, u_max, 0)
        >>> rbf = build_controller(load_experiment("linear-cars", ["controller.num_basis=3"]), *args)
        >>> type(rbf).__name__, tuple(rbf.centres.shape)  # 3 centres in the 4-dim state
        ('RBFController', (3, 4))
        >>> lin = build_controller(load_experiment("linear-cars", ["controller.type=linear"]), *args)
        >>> type(lin).__name__, lin.state_dim, lin.action_dim
        ('LinearController', 4, 1)
    """
    F, n_pol = max_action.shape[0], len(features.policy_dims)  # type: ignore[arg-type]
    spec = config.controller
    gen = torch.Generator().manual_seed(seed)
    if spec.type == "linear":
        return LinearController(n_pol, F, max_action, spec.squash, generator=gen)
    m_z, s_z = normalizer.normalize_gaussian(initial_mean, initial_cov)
    m_phi, s_phi, _ = features.moments(m_z, s_z)
    m_pol, s_pol = select(m_phi, s_phi, features.policy_dims)  # type: ignore[arg-type]
    s_pol = 0.5 * (s_pol + s_pol.T) + 1e-9 * torch.eye(n_pol, dtype=torch.float64)
    return RBFController(
        n_pol,
        F,
        spec.num_basis,
        max_action,
        spec.squash,
        initial_mean=m_pol,
        initial_cov=s_pol,
        generator=gen,
    )


def next_model(
    config: ExperimentConfig, X: Tensor, Y: Tensor, previous: MGPR | None, seed: int
) -> MGPR:
    """The dynamics GP for this iteration's data ``X: (n, E)``, ``Y: (n, D)``: the previous one
    with the new data, or a new one.

    ``model.type = "exact"`` keeps :class:`MGPR`; ``"sparse"`` uses :class:`SparseMGPR` with
    ``M = min(model.inducing, n)`` inducing inputs; ``"auto"`` switches to the sparse GP once
    ``n > model.sparse_above``. A new model starts from the previous one's (unconstrained)
    hyperparameters exactly, and its inducing inputs, topped up with random data points (drawn
    with ``seed``) when ``M`` grows.

    Example:
        >>> import torch
        >>> from safe_pilco.experiment.config import load_experiment
        >>> X = torch.randn(10, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> Y = 0.1 * X[:, :4]
        >>> gp = next_model(load_experiment("linear-cars"), X, Y, None, seed=0)  # model.type = "auto"
        >>> type(gp).__name__, next_model(load_experiment("linear-cars"), X, Y, gp, seed=0) is gp
        ('MGPR', True)
        >>> sparse = load_experiment("linear-cars", ["model.type=sparse", "model.inducing=4", "safety.verify=none"])
        >>> sp = next_model(sparse, X, Y, gp, seed=0)
        >>> type(sp).__name__, sp.num_inducing, bool(torch.equal(sp.lengthscales, gp.lengthscales))
        ('SparseMGPR', 4, True)
    """
    spec = config.model
    n = X.shape[0]
    sparse = spec.type == "sparse" or (spec.type == "auto" and n > spec.sparse_above)
    wanted = min(spec.inducing, n)
    if previous is not None and isinstance(previous, SparseMGPR) == sparse:
        if not sparse or previous.num_inducing >= wanted:
            previous.set_data(X, Y)
            return previous
    floor = spec.noise_floor
    if not sparse:
        model = MGPR(X, Y, noise_floor=floor)
    else:
        gen = torch.Generator().manual_seed(seed)
        inducing = X[torch.randperm(n, generator=gen)[:wanted]]
        if isinstance(previous, SparseMGPR):
            keep = previous.inducing.detach()
            inducing = torch.cat([keep, inducing[: wanted - keep.shape[0]]])
        model = SparseMGPR(X, Y, inducing=inducing, noise_floor=floor)
    if previous is not None:
        shared = {k: v for k, v in previous.parameter_state().items() if k != "_inducing"}
        model.load_parameter_state(model.parameter_state() | shared)
    return model


def build_pilco(
    config: ExperimentConfig,
    model: MGPR,
    controller: Controller,
    raw_cost: Cost,
    normalizer: StateNormalizer,
    initial_mean: Tensor,
    initial_cov: Tensor,
    features: StateFeatures,
) -> PILCO:
    """The PILCO problem in normalised units: the model, controller, the cost wrapped to read
    normalised states, and the normalised initial state ``N(m0, S0)``.

    Example:
        >>> import torch
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.policy.controllers import LinearController
        >>> from safe_pilco.policy.costs import QuadraticCost
        >>> from safe_pilco.policy.features import StateFeatures
        >>> from safe_pilco.transforms import StateNormalizer
        >>> config = load_experiment("linear-cars", ["horizon=3"])
        >>> gp = MGPR(torch.zeros(4, 2, dtype=torch.float64), torch.zeros(4, 1, dtype=torch.float64))
        >>> cost = QuadraticCost(torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
        >>> m0, S0 = torch.tensor([3.0], dtype=torch.float64), torch.tensor([[4.0]], dtype=torch.float64)
        >>> pilco = build_pilco(config, gp, LinearController(1, 1), cost, StateNormalizer([1.0], [2.0]),
        ...                     m0, S0, StateFeatures.identity(1))
        >>> pilco.horizon, pilco.initial_mean.tolist(), pilco.initial_cov.tolist()  # z = (x - 1) / 2
        (3, [1.0], [[1.0]])
    """
    m_z, s_z = normalizer.normalize_gaussian(initial_mean, initial_cov)
    return PILCO(
        model,
        controller,
        NormalizedCost(raw_cost, normalizer),
        config.horizon,
        m_z,
        s_z,
        features=features,
    )


def build_risk_estimator(
    config: ExperimentConfig, constraints: Sequence[Constraint], normalizer: StateNormalizer
) -> RiskEstimator | None:
    """The risk estimator of the constraints (``None`` without constraints).

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.transforms import StateNormalizer
        >>> config = load_experiment("linear-cars")
        >>> estimator = build_risk_estimator(config, build_constraints(config, 4), StateNormalizer.identity(4))
        >>> type(estimator).__name__, build_risk_estimator(config, [], StateNormalizer.identity(4))
        ('RiskEstimator', None)
    """
    if not constraints:
        return None
    return RiskEstimator(constraints, config.safety.aggregation, normalizer=normalizer)


def build_verifier(
    config: ExperimentConfig,
    constraints: Sequence[Constraint],
    normalizer: StateNormalizer,
    seed: int,
) -> SampledVerifier | None:
    """Sampled verification (``safety.verify = "samples"``, ``verify_samples``,
    ``verify_confidence``) of the constraints, its draws seeded by ``seed``; ``None`` for
    ``"none"``.

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.transforms import StateNormalizer
        >>> config = load_experiment("linear-cars")  # verify = "samples"
        >>> constraints, identity = build_constraints(config, 4), StateNormalizer.identity(4)
        >>> type(build_verifier(config, constraints, identity, seed=0)).__name__
        'SampledVerifier'
        >>> print(build_verifier(load_experiment("linear-cars", ["safety.verify=none"]), constraints, identity, seed=0))
        None
    """
    safety = config.safety
    if safety.verify == "none" or not constraints:
        return None
    return SampledVerifier(
        constraints,
        safety.verify_samples,
        safety.verify_confidence,
        normalizer=normalizer,
        seed=seed,
    )


def build_safe_pilco(
    config: ExperimentConfig,
    pilco: PILCO,
    estimator: RiskEstimator,
    penalty: float,
    verifier: SampledVerifier | None = None,
) -> SafePILCO:
    """Safe-PILCO's accept/reject rule (table ``safety``) around ``pilco``, at penalty λ, with
    sampled verification when ``verifier`` is given (:func:`build_verifier`).

    Example:
        >>> import torch
        >>> from safe_pilco.experiment.config import load_experiment
        >>> from safe_pilco.models import MGPR
        >>> from safe_pilco.pilco import PILCO
        >>> from safe_pilco.policy.controllers import LinearController
        >>> from safe_pilco.transforms import StateNormalizer
        >>> from safe_pilco.policy.features import StateFeatures
        >>> config = load_experiment("linear-cars")  # threshold 0.05
        >>> gp = MGPR(torch.zeros(4, 5, dtype=torch.float64), torch.zeros(4, 4, dtype=torch.float64))
        >>> m0, S0 = torch.zeros(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
        >>> pilco = PILCO(gp, LinearController(4, 1), build_cost(config, StateFeatures.identity(4)), 2, m0, S0)
        >>> constraints = build_constraints(config, 4)
        >>> safe = build_safe_pilco(config, pilco, build_risk_estimator(config, constraints, StateNormalizer.identity(4)), 300.0)
        >>> safe.pilco is pilco, safe.threshold, safe.penalty
        (True, 0.05, 300.0)
    """
    safety = config.safety
    return SafePILCO(
        pilco,
        estimator,
        safety.threshold,
        penalty,
        increase=safety.increase,
        decrease=safety.decrease,
        relax_below=safety.relax_below,
        max_attempts=safety.max_attempts,
        verifier=verifier,
    )


def build_monitor_dims(
    config: ExperimentConfig, constraints: Sequence[Constraint], state_dim: int
) -> tuple[int, ...]:
    """The coordinates the monitor watches: ``safety.monitor_dims``, or (empty) the coordinates
    the constraints read (:func:`~safe_pilco.safety.monitor.constrained_dims`).

    Example:
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars")  # a box on x1, x2 (state coordinates 0 and 2)
        >>> build_monitor_dims(config, build_constraints(config, 4), 4)
        (0, 2)
        >>> build_monitor_dims(load_experiment("linear-cars", ["safety.monitor_dims=[0,7]"]), [], 4)
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.ConfigError: safety.monitor_dims: expected distinct indices in [0, 4), got [0, 7]
    """
    dims = tuple(config.safety.monitor_dims) or constrained_dims(constraints)
    if any(d >= state_dim for d in dims) or len(set(dims)) != len(dims):
        raise ConfigError(
            f"safety.monitor_dims: expected distinct indices in [0, {state_dim}), got {list(dims)}"
        )
    return dims


def build_backup_controller(
    config: ExperimentConfig, state_dim: int, low: np.ndarray, high: np.ndarray
) -> LinearBackup:
    """The monitor's backup controller ``u = clip(-K (x - r), low, high)`` of
    ``safety.monitor_gain`` (``K``: one row of ``state_dim`` numbers per action) and
    ``safety.monitor_reference`` (``r``; empty: zeros).

    Example:
        >>> import numpy as np
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars", ["safety.monitor_gain=[[0.5, 0.0, 0.0, 0.0]]"])
        >>> backup = build_backup_controller(config, 4, np.array([-0.4]), np.array([0.4]))
        >>> backup(np.array([0.6, 0.0, 0.0, 0.0])).tolist(), backup(np.array([2.0, 0.0, 0.0, 0.0])).tolist()
        ([-0.3], [-0.4])
        >>> build_backup_controller(load_experiment("linear-cars"), 4, np.array([-0.4]), np.array([0.4]))
        Traceback (most recent call last):
        ...
        safe_pilco.experiment.rules.ConfigError: safety.monitor_gain: expected 1 row(s) of 4 numbers (one row per action), got shape (0,)
    """
    spec = config.safety
    gain = np.array(spec.monitor_gain, dtype=np.float64)
    F = np.asarray(low).reshape(-1).shape[0]
    if gain.shape != (F, state_dim):
        raise ConfigError(
            f"safety.monitor_gain: expected {F} row(s) of {state_dim} numbers (one row per "
            f"action), got shape {tuple(gain.shape)}"
        )
    reference = np.array(spec.monitor_reference or [0.0] * state_dim, dtype=np.float64)
    if reference.shape != (state_dim,):
        raise ConfigError(
            f"safety.monitor_reference: expected {state_dim} numbers, got {reference.shape[0]}"
        )
    return LinearBackup(gain, reference, low, high)
