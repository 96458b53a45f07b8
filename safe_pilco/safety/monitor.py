r"""The in-episode monitor: is the real system still inside the tube its prediction promised?

A learned episode runs a policy whose trajectory was predicted by moment matching,
``x_t ~ N(m_t, S_t)`` for ``t = 0..T`` (raw units). At every decision ``t >= 1`` the monitor
compares the realised state with that prediction on the monitored coordinates ``I`` (by default
the coordinates the constraints read) through the squared Mahalanobis distance

.. math::

    d^2_t = (x_{t,I} - m_{t,I})^\top \, (S_{t,II})^{-1} \, (x_{t,I} - m_{t,I}).

If the prediction were right, :math:`d^2_t \sim \chi^2_k` with ``k = |I|``, so
``d²_t > q = F⁻¹_{χ²_k}(c)`` (``c``: the configured confidence, :func:`scipy.stats.chi2.ppf`)
happens with probability ``1 - c`` at any one step: the realised state has left the predicted
tube, and the predictions for the rest of the episode (made assuming it would not) no longer
describe the system. The test is per step (no correction for the ``T`` steps): under a correct
prediction an episode leaves the tube at *some* step with probability at most ``T (1 - c)``.
Step 0 is not checked: ``N(m_0, S_0)`` is the configured initial distribution, not a
prediction of the model.

What happens then (:data:`MONITOR_ACTIONS`):

* ``"record"``: nothing; every step outside the tube is recorded;
* ``"zero"``: the zero action (projected onto the action bounds) from that step to the end;
* ``"filter"``: the policy's actions pass through the run-time safety filter
  (:class:`~safe_pilco.safety.filter.SafetyFilter`) from that step to the end;
* ``"controller"``: a given linear state feedback ``u = clip(-K (x - r))``
  (:class:`LinearBackup`) from that step to the end;
* ``"stop"``: the episode ends at that step, before acting
  (:class:`~safe_pilco.experiment.rollout.EndEpisode`).

A hand-over is final for the episode (the backup keeps control even if the state re-enters the
tube). The distances are still computed at every step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular
from scipy.stats import chi2

from ..experiment.rollout import EndEpisode
from .constraints import Constraint, HalfspaceConstraint

__all__ = [
    "MONITOR_ACTIONS",
    "LinearBackup",
    "MonitorEvent",
    "MonitoredPolicy",
    "TubeMonitor",
    "constrained_dims",
]

#: What the monitor does when the state leaves the predicted tube (see the module doc).
MONITOR_ACTIONS = ("record", "zero", "filter", "controller", "stop")

Policy = Callable[[np.ndarray], np.ndarray]


def constrained_dims(constraints: Sequence[Constraint]) -> tuple[int, ...]:
    """The state coordinates the constraints read, sorted: a box's or an obstacle's ``dims``, a
    half-space's coordinates with a non-zero normal component.

    Example:
        >>> from safe_pilco.safety import BoxConstraint, HalfspaceConstraint
        >>> constrained_dims([BoxConstraint([-1.0], [1.0], [2]), HalfspaceConstraint([0.0, 1.0, 0.0], 1.0)])
        (1, 2)
    """
    dims: set[int] = set()
    for c in constraints:
        if isinstance(c, HalfspaceConstraint):
            dims.update(int(i) for i in np.flatnonzero(c.a.numpy()))
        else:
            dims.update(int(i) for i in c.dims)
    return tuple(sorted(dims))


class TubeMonitor:
    """The squared Mahalanobis distance of realised states from a predicted trajectory.

    Args:
        means: ``(T + 1, D)`` predicted state means (raw units; index 0: the initial state).
        covs: ``(T + 1, D, D)`` predicted state covariances.
        dims: the monitored coordinates ``I`` (``k = len(dims) >= 1``).
        confidence: ``c`` in ``(0, 1)``; the threshold is ``q = F⁻¹_{χ²_k}(c)``.

    A predicted covariance is factorised once per step (Cholesky of ``S_{t,II}``; where it is
    not positive definite, of ``S_{t,II} + τ I`` with ``τ = max(1e-12 · |tr S_{t,II}| / k,
    1e-300)``, its eigenvalues clamped at ``τ`` if need be), so that a degenerate prediction
    has a finite, very large distance for any realised deviation.

    Example:
        >>> means = np.zeros((3, 2))
        >>> covs = np.broadcast_to(np.diag([4.0, 1.0]), (3, 2, 2))
        >>> monitor = TubeMonitor(means, covs, dims=[0], confidence=0.95)
        >>> round(monitor.threshold, 4)  # chi2(1).ppf(0.95) = 1.96 ** 2
        3.8415
        >>> monitor.distance(1, np.array([4.0, 9.0]))  # (4 / 2) ** 2, dimension 1 not monitored
        4.0
    """

    def __init__(
        self, means: np.ndarray, covs: np.ndarray, dims: Sequence[int], confidence: float
    ) -> None:
        means = np.asarray(means, dtype=np.float64)
        covs = np.asarray(covs, dtype=np.float64)
        if means.ndim != 2 or covs.shape != means.shape + means.shape[-1:]:
            raise ValueError(
                f"means {means.shape}, covs {covs.shape}: expected (T + 1, D) and (T + 1, D, D)"
            )
        D = means.shape[1]
        dims = tuple(int(d) for d in dims)
        if not dims or any(not 0 <= d < D for d in dims) or len(set(dims)) != len(dims):
            raise ValueError(f"dims: expected distinct state indices in [0, {D}), got {list(dims)}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence: expected 0 < c < 1, got {confidence}")
        self.dims, self.confidence = dims, float(confidence)
        self.threshold = float(chi2.ppf(confidence, len(dims)))
        idx = np.array(dims)
        self.means = means[:, idx]
        S = covs[:, idx[:, None], idx[None, :]]
        S = 0.5 * (S + np.swapaxes(S, -1, -2))
        self._chol = np.stack([_cholesky(s) for s in S])

    @property
    def steps(self) -> int:
        """``T + 1``: the predicted states."""
        return int(self.means.shape[0])

    def distance(self, t: int, state: np.ndarray) -> float:
        """``d²_t`` of the realised state ``state: (D,)`` at step ``t``."""
        if not 0 <= t < self.steps:
            raise ValueError(f"t: expected a step in [0, {self.steps}), got {t}")
        diff = np.asarray(state, dtype=np.float64)[list(self.dims)] - self.means[t]
        white = solve_triangular(self._chol[t], diff, lower=True)
        return float(white @ white)

    def distances(self, states: np.ndarray) -> np.ndarray:
        """``d²_t`` of a realised trajectory ``states: (N, D)``, ``N <= T + 1``: ``(N,)``."""
        return np.array([self.distance(t, s) for t, s in enumerate(np.asarray(states))])


def _cholesky(S: np.ndarray) -> np.ndarray:
    """The Cholesky factor of ``S: (k, k)``, jittered when it is not positive definite."""
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        k = S.shape[0]
        tau = max(1e-12 * abs(float(np.trace(S))) / k, 1e-300)
        try:
            return np.linalg.cholesky(S + tau * np.eye(k))
        except np.linalg.LinAlgError:  # indefinite by more than τ: clamp the eigenvalues
            w, V = np.linalg.eigh(S)
            return np.linalg.cholesky((V * np.maximum(w, tau)) @ V.T + tau * np.eye(k))


@dataclass(frozen=True)
class MonitorEvent:
    """One step at which the realised state was outside the tube and the monitor acted:
    ``step`` ``t``, ``distance`` ``d²_t``, ``threshold`` ``q`` and ``action`` (one of
    :data:`MONITOR_ACTIONS`).

    Example:
        >>> event = MonitorEvent(step=4, distance=12.5, threshold=9.2, action=MONITOR_ACTIONS[0])
        >>> event.distance > event.threshold, event.action in MONITOR_ACTIONS
        (True, True)
    """

    step: int
    distance: float
    threshold: float
    action: str


@dataclass
class LinearBackup:
    """A linear state-feedback backup controller ``u = clip(-K (x - r), low, high)``.

    Attributes:
        gain: ``K``, ``(F, D)``.
        reference: ``r``, ``(D,)``.
        low, high: the action bounds, ``(F,)`` each.

    Example:
        >>> brake = LinearBackup(np.array([[0.0, 2.0]]), np.zeros(2), np.array([-1.0]), np.array([1.0]))
        >>> brake(np.array([5.0, 0.25])).tolist(), brake(np.array([5.0, -3.0])).tolist()
        ([-0.5], [1.0])
    """

    gain: np.ndarray
    reference: np.ndarray
    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        self.gain = np.atleast_2d(np.asarray(self.gain, dtype=np.float64))
        F, D = self.gain.shape
        self.reference = np.asarray(self.reference, dtype=np.float64).reshape(-1)
        self.low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        if self.reference.shape != (D,):
            raise ValueError(f"reference: expected {D} numbers, got {self.reference.shape[0]}")
        if self.low.shape != (F,) or self.high.shape != (F,):
            raise ValueError(f"low, high: expected {F} numbers each")

    def __call__(self, state: np.ndarray) -> np.ndarray:
        u = -self.gain @ (np.asarray(state, dtype=np.float64) - self.reference)
        return np.clip(u, self.low, self.high)


@dataclass
class MonitoredPolicy:
    """``state -> action`` of ``policy`` under a :class:`TubeMonitor`; one instance per episode.

    Call ``t`` (counted from 0) receives the realised state ``x_t``; at the first ``t >= 1``
    with ``d²_t > q`` the monitor acts as ``action`` says (module doc): ``"record"`` keeps the
    policy and records every such step; ``"zero"``, ``"filter"`` and ``"controller"`` hand
    control to ``backup`` (a function ``state -> action``) for the rest of the episode;
    ``"stop"`` raises :class:`~safe_pilco.experiment.rollout.EndEpisode`, which ends the rollout
    before acting at ``x_t``.

    Attributes:
        events: the :class:`MonitorEvent` of each hand-over (at most one) or, for
            ``"record"``, of each step outside the tube.
        distances: ``d²_t`` of every call.
        backup_steps: per call, whether the backup chose the action.

    Example:
        >>> monitor = TubeMonitor(np.zeros((4, 1)), np.ones((4, 1, 1)), [0], 0.99)  # q = 6.63
        >>> policy = MonitoredPolicy(lambda x: np.array([1.0]), monitor, "zero", lambda x: np.zeros(1))
        >>> [float(policy(np.array([x]))[0]) for x in (9.0, 1.0, 3.0, 0.0)]  # leaves at t = 2
        [1.0, 1.0, 0.0, 0.0]
        >>> policy.events[0].step, policy.events[0].distance
        (2, 9.0)
    """

    policy: Policy
    monitor: TubeMonitor
    action: str = "record"
    backup: Policy | None = None
    events: list[MonitorEvent] = field(default_factory=list)
    distances: list[float] = field(default_factory=list)
    backup_steps: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.action not in MONITOR_ACTIONS:
            raise ValueError(
                f"action: expected one of {', '.join(MONITOR_ACTIONS)}, got {self.action!r}"
            )
        if self.action in ("zero", "filter", "controller") and self.backup is None:
            raise ValueError(f"backup: expected a policy for action {self.action!r}, got None")

    @property
    def handed_over(self) -> bool:
        """Whether control was handed to the backup (or the episode stopped)."""
        return self.action != "record" and bool(self.events)

    @property
    def outside(self) -> int:
        """Steps ``t >= 1`` at which the state was outside the tube."""
        q = self.monitor.threshold
        return sum(d > q for d in self.distances[1:])

    def __call__(self, state: np.ndarray) -> np.ndarray:
        t = len(self.distances)
        d = self.monitor.distance(t, state)
        self.distances.append(d)
        if t >= 1 and d > self.monitor.threshold and not self.handed_over:
            self.events.append(MonitorEvent(t, d, self.monitor.threshold, self.action))
            if self.action == "stop":
                raise EndEpisode(f"monitor: d² = {d:.3g} > {self.monitor.threshold:.3g} at {t}")
        use_backup = self.handed_over and self.action != "stop"
        self.backup_steps.append(use_backup)
        if use_backup:
            assert self.backup is not None
            return self.backup(state)
        return self.policy(state)

    def arrays(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """What a learned episode's file records, for the episode's realised ``states:
        (N, D)``: ``monitor_distance (N,)`` (``d²_t`` of every state, the last one included),
        ``monitor_outside (N,)`` (``d²_t > q`` for ``t >= 1``), ``monitor_threshold ()``,
        ``monitor_confidence ()``, ``monitor_dims (k,)``, ``monitor_backup (N - 1,)`` (the
        backup chose the action), and the events as ``monitor_event_step (E,)``,
        ``monitor_event_distance (E,)``, ``monitor_event_threshold (E,)``,
        ``monitor_event_action (E,)`` (strings)."""
        d = self.monitor.distances(states)
        outside = d > self.monitor.threshold
        outside[:1] = False
        steps = np.asarray(states).shape[0] - 1
        events = self.events
        return {
            "monitor_distance": d,
            "monitor_outside": outside,
            "monitor_threshold": np.array(self.monitor.threshold),
            "monitor_confidence": np.array(self.monitor.confidence),
            "monitor_dims": np.array(self.monitor.dims, dtype=np.int64),
            "monitor_backup": np.array(self.backup_steps[:steps], dtype=bool),
            "monitor_event_step": np.array([e.step for e in events], dtype=np.int64),
            "monitor_event_distance": np.array([e.distance for e in events], dtype=np.float64),
            "monitor_event_threshold": np.array([e.threshold for e in events], dtype=np.float64),
            "monitor_event_action": np.array([e.action for e in events], dtype="<U10"),
        }
