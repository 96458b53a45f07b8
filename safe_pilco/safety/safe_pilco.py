"""Safe-PILCO (Polymenakos, Abate & Roberts 2019): penalised and rejecting policy search.

The objective is ``J_λ = Σ_t E[c(x_t)] + λ · risk`` with ``λ > 0`` (a larger ``λ`` is always more
conservative), where ``risk`` is the :class:`~safe_pilco.safety.risk.RiskEstimator`'s aggregated
violation probability of the same propagated trajectory. After each optimisation the candidate's
predicted risk is compared with the threshold ``ε``:

* ``risk < ε``: accepted; if moreover ``risk < relax_below · ε`` (``¼`` by default) the penalty is
  relaxed, ``λ ← decrease · λ`` (0.75), for the next call;
* otherwise rejected: ``λ ← increase · λ`` (1.5) and the policy is re-optimised on the *same*
  model, up to ``max_attempts`` times.

With a ``verifier`` (sampled verification, :class:`~safe_pilco.safety.sampling.SampledVerifier`:
``S`` whole trajectories drawn from the GP posterior), a candidate that passed ``risk < ε`` is
accepted only when the Clopper–Pearson upper bound ``p̄`` of its sampled violation rate is below
``ε`` as well; otherwise it is rejected exactly as above. The penalty is then relaxed only when
``max(risk, p̄) < relax_below · ε``. The fallbacks below pass the same two tests.

When no candidate is accepted, the last accepted parameters (then ``backup``, if given) are tried
in turn: the first whose predicted risk *under the current model* is below ``ε`` is put back in
the controller. If neither qualifies, the controller gets back the parameters it had before the
call and the decision is not executable. **A rejected candidate is never left in the
controller**: a caller that rolls out ``pilco.controller`` only when
:attr:`SafeDecision.executable` is true never executes a policy judged unsafe.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..errors import NumericalError
from ..pilco import PILCO
from .risk import RiskEstimator
from .sampling import SampledRisk, SampledVerifier

logger = logging.getLogger(__name__)


@dataclass
class SafeDecision:
    """The outcome of one :meth:`SafePILCO.optimize_policy` call.

    Attributes:
        accepted: a candidate met ``risk < ε``.
        executable: the controller now holds a policy that may be run (the accepted candidate, an
            earlier accepted one, or the backup); ``False`` means: run nothing.
        source: ``"accepted"``, ``"previous"`` (last accepted policy kept), ``"backup"`` or
            ``"none"``.
        risk: predicted risk of the policy now in the controller (``nan`` if none).
        per_constraint_risk: the same, per constraint.
        expected_cost: its predicted expected cost.
        penalty: ``λ`` used in the last attempt; ``next_penalty``: ``λ`` for the next call.
        attempts: optimisations run; ``candidate_risks``: predicted risk of each candidate.
        candidate_verdicts: per candidate, ``"accepted"``, ``"risk"`` (moment-matched risk
            ``>= ε``), ``"samples"`` (sampled upper bound ``>= ε``) or ``"failed"`` (the
            optimisation or its evaluation failed numerically).
        sampled_risk, sampled_risk_bound: the sampled violation rate of the policy now in the
            controller and its Clopper–Pearson upper bound (``None`` without verification or
            when nothing is executable); ``verify_samples``, ``verify_confidence``: ``S`` and the
            bound's confidence (``None`` without verification).
        candidate_sampled_risks, candidate_sampled_bounds: the same per candidate (``None`` for
            a candidate that was not sampled: its moment-matched risk failed already).

    Example:
        >>> d = SafeDecision(True, True, "accepted", 0.01, [0.01], 3.2, 1.0, 0.75, 1, [0.01])
        >>> d.executable, d.to_dict()["next_penalty"], d.to_dict()["sampled_risk"]
        (True, 0.75, None)
    """

    accepted: bool
    executable: bool
    source: str
    risk: float
    per_constraint_risk: list[float]
    expected_cost: float
    penalty: float
    next_penalty: float
    attempts: int
    candidate_risks: list[float] = field(default_factory=list)
    candidate_verdicts: list[str] = field(default_factory=list)
    sampled_risk: float | None = None
    sampled_risk_bound: float | None = None
    verify_samples: int | None = None
    verify_confidence: float | None = None
    candidate_sampled_risks: list[float | None] = field(default_factory=list)
    candidate_sampled_bounds: list[float | None] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The decision as a plain dict (every field, lists copied): the JSON of the run's log."""
        return asdict(self)


class SafePILCO:
    """Wraps a :class:`~safe_pilco.pilco.PILCO` with a risk estimator and the accept/reject rule.

    Args:
        pilco: the PILCO instance (model, controller, cost, horizon, initial state).
        risk_estimator: turns the predicted states into violation probabilities.
        threshold: ``ε ∈ (0, 1)``, the largest acceptable predicted risk.
        penalty: initial ``λ > 0``.
        increase, decrease: factors applied to ``λ`` after a rejection (``> 1``) and after an
            acceptance with risk below ``relax_below · ε`` (``(0, 1]``).
        max_attempts: optimisations per call before giving up.
        backup: parameters (a ``state_dict``) of a controller that may be run when no candidate
            has ever been accepted.
        verifier: sampled verification (called as ``verifier(pilco, draw)``, returning a
            :class:`~safe_pilco.safety.sampling.SampledRisk`); ``None``: the moment-matched risk
            alone decides.

    Example:
        >>> from safe_pilco import MGPR, PILCO, LinearController, SaturatingCost
        >>> from safe_pilco.safety import HalfspaceConstraint, RiskEstimator, SafePILCO
        >>> gen = torch.Generator().manual_seed(0)
        >>> xu = 2 * torch.rand(30, 2, generator=gen, dtype=torch.float64) - 1  # [x, u]
        >>> model = MGPR(xu, 0.5 * xu[:, 1:])  # a GP of x' - x = 0.5 u (hyperparameters unfitted)
        >>> pilco = PILCO(
        ...     model,
        ...     LinearController(1, 1, max_action=1.0, generator=gen),
        ...     SaturatingCost(torch.tensor([0.5], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)),
        ...     4,  # horizon T
        ...     torch.zeros(1, dtype=torch.float64),
        ...     0.01 * torch.eye(1, dtype=torch.float64),
        ... )
        >>> safe = SafePILCO(pilco, RiskEstimator([HalfspaceConstraint([1.0], 3.0)]), threshold=0.05)
        >>> decision = safe.optimize_policy(maxiter=5, seed=0)  # x <= 3 is easy to keep
        >>> decision.accepted, decision.source, decision.risk < 0.05
        (True, 'accepted', True)
    """

    def __init__(
        self,
        pilco: PILCO,
        risk_estimator: RiskEstimator,
        threshold: float,
        penalty: float = 1.0,
        *,
        increase: float = 1.5,
        decrease: float = 0.75,
        relax_below: float = 0.25,
        max_attempts: int = 5,
        backup: dict[str, Tensor] | None = None,
        verifier: SampledVerifier | None = None,
    ) -> None:
        if not (0.0 < threshold < 1.0):
            raise ValueError(f"threshold: expected 0 < ε < 1, got {threshold}")
        if not (penalty > 0.0 and math.isfinite(penalty)):
            raise ValueError(f"penalty: expected a finite λ > 0, got {penalty}")
        if not increase > 1.0:
            raise ValueError(f"increase: expected > 1, got {increase}")
        if not (0.0 < decrease <= 1.0):
            raise ValueError(f"decrease: expected 0 < decrease <= 1, got {decrease}")
        if not (0.0 < relax_below <= 1.0):
            raise ValueError(f"relax_below: expected 0 < relax_below <= 1, got {relax_below}")
        if max_attempts < 1:
            raise ValueError(f"max_attempts: expected >= 1, got {max_attempts}")
        self.pilco, self.risk_estimator = pilco, risk_estimator
        self.threshold, self.penalty = float(threshold), float(penalty)
        self.increase, self.decrease, self.relax_below = increase, decrease, relax_below
        self.max_attempts = int(max_attempts)
        self.backup = None if backup is None else copy.deepcopy(backup)
        self.last_accepted: dict[str, Tensor] | None = None
        self.verifier = verifier

    def objective(self, penalty: float | None = None, *, reduce: bool = True) -> Tensor:
        """``J + λ · risk`` from one propagation, averaged over the initial distributions
        (``reduce=False``: one value per initial distribution). ``penalty``: ``λ`` (default: the
        current :attr:`penalty`)."""
        lam = self.penalty if penalty is None else penalty
        means, covs = self.pilco.propagate()
        risk = self.risk_estimator.trajectory_risk(means, covs).penalty
        value = self.pilco.trajectory_cost(means, covs) + lam * risk
        return value.mean() if reduce else value

    def evaluate(self) -> tuple[float, list[float], float]:
        """Predicted ``(risk, per-constraint risk, expected cost)`` of the current controller."""
        with torch.no_grad():
            means, covs = self.pilco.propagate()
            risk = self.risk_estimator.trajectory_risk(means, covs)
            cost = self.pilco.trajectory_cost(means, covs)
        total = float(risk.total.max())  # the worst initial distribution decides
        per_k = risk.per_constraint.reshape(-1, risk.per_constraint.shape[-1]).amax(0).tolist()
        return total, per_k, float(cost.mean())

    def _check(self, risk: float, draw: int) -> tuple[str, SampledRisk | None]:
        """The verdict on the policy in the controller: ``"accepted"``, ``"failed"``,
        ``"risk"`` or ``"samples"`` (see :class:`SafeDecision`), with its sampled risk when
        it was sampled (only after ``risk < ε``)."""
        if not math.isfinite(risk):
            return "failed", None
        if risk >= self.threshold:
            return "risk", None
        if self.verifier is None:
            return "accepted", None
        sampled = self.verifier(self.pilco, draw)
        return ("accepted" if sampled.upper_bound < self.threshold else "samples"), sampled

    def _decision(
        self,
        accepted: bool,
        source: str,
        evaluation: tuple[float, list[float], float],
        sampled: SampledRisk | None,
        penalty: float,
        attempts: int,
        log: tuple[list[float], list[str], list[SampledRisk | None]],
    ) -> SafeDecision:
        risks, verdicts, samples = log
        verifier = self.verifier
        return SafeDecision(
            accepted,
            source != "none",
            source,
            *evaluation,
            penalty,
            self.penalty,
            attempts,
            risks,
            verdicts,
            None if sampled is None else sampled.estimate,
            None if sampled is None else sampled.upper_bound,
            None if verifier is None else verifier.samples,
            None if verifier is None else verifier.confidence,
            [None if r is None else r.estimate for r in samples],
            [None if r is None else r.upper_bound for r in samples],
        )

    def optimize_policy(
        self, maxiter: int = 50, restarts: int = 1, *, seed: int | None = None
    ) -> SafeDecision:
        """Optimise, check the predicted risk (and, with a verifier, the sampled upper bound),
        accept or re-optimise with a larger ``λ``."""
        controller = self.pilco.controller
        before = copy.deepcopy(controller.state_dict())
        log: tuple[list[float], list[str], list[SampledRisk | None]] = ([], [], [])
        lam = self.penalty
        for attempt in range(1, self.max_attempts + 1):
            try:
                self.pilco.optimize_policy(
                    maxiter,
                    restarts if attempt == 1 else 1,
                    seed=None if seed is None else seed + attempt,
                    objective=lambda lam=lam: self.objective(lam, reduce=False),
                )
                risk, per_k, cost = self.evaluate()
            except NumericalError as exc:
                logger.warning("Safe-PILCO attempt %d failed: %s", attempt, exc)
                risk, per_k, cost = math.nan, [], math.nan
            verdict, sampled = self._check(risk, attempt)
            for entry, item in zip(log, (risk, verdict, sampled), strict=True):
                entry.append(item)  # type: ignore[attr-defined]
            if verdict == "accepted":
                self.last_accepted = copy.deepcopy(controller.state_dict())
                worst = risk if sampled is None else max(risk, sampled.upper_bound)
                self.penalty = (
                    lam * self.decrease if worst < self.relax_below * self.threshold else lam
                )
                decision = self._decision(
                    True, "accepted", (risk, per_k, cost), sampled, lam, attempt, log
                )
                logger.info("Safe-PILCO accepted: %s", decision)
                return decision
            lam *= self.increase
        self.penalty = lam
        source, evaluation, kept = "none", (math.nan, [], math.nan), None
        for draw, (name, params) in enumerate(
            (("previous", self.last_accepted), ("backup", self.backup)),
            start=self.max_attempts + 1,
        ):
            if params is None:
                continue
            controller.load_state_dict(params)
            try:
                evaluation = self.evaluate()
            except NumericalError:
                evaluation = (math.nan, [], math.nan)
            verdict, kept = self._check(evaluation[0], draw)
            if verdict == "accepted":
                source = name
                break
        if source == "none":
            controller.load_state_dict(before)
            evaluation, kept = (math.nan, [], math.nan), None
        decision = self._decision(
            False, source, evaluation, kept, lam / self.increase, self.max_attempts, log
        )
        logger.info("Safe-PILCO rejected every candidate: %s", decision)
        return decision
