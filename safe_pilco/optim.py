"""L-BFGS from one starting point, rolled back to its last finite point on numerical trouble.

The one optimiser loop of the package: the policy search (:meth:`PILCO.optimize_policy
<safe_pilco.pilco.PILCO.optimize_policy>`) and the GP fit (:meth:`MGPR.fit
<safe_pilco.models.mgpr.MGPR.fit>`) run :func:`minimize_lbfgs` once per restart, restarts one
after the other.

The objective is ``evaluate(point, with_grad) -> (value, grads) | None``. A point that cannot be
evaluated (``None``), a non-finite value or a non-finite gradient is handed to the line search as
``+inf`` with a zero gradient, so the search backs off; the run remembers its last point with a
finite value and gradient, and returns to it when its final point is not finite.

A ``monitor(evaluation, value)`` is told of every evaluation the search makes (its number in
this run, from 1, and the objective, ``inf`` where it was not finite): the hook the progress
display uses (:class:`safe_pilco.progress.OptimizerProgress`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

#: One evaluation: the objective (a 0-dim tensor) and, when asked for, its gradient with respect
#: to each parameter (same shapes); ``None`` when the point could not be evaluated.
Evaluation = tuple[Tensor, list[Tensor] | None] | None

#: ``evaluate(point, with_grad)``: the :data:`Evaluation` at ``point`` (one tensor per
#: parameter, not to be modified), with the gradient when ``with_grad``.
Evaluate = Callable[[list[Tensor], bool], Evaluation]

#: ``monitor(evaluation, value)``: called after each evaluation of the search (numbered from 1
#: within the run) with its objective (``inf`` where it was not finite or failed).
Monitor = Callable[[int, float], None]

#: How many recent finite evaluations a run remembers: L-BFGS ends on a point its line search
#: evaluated, so the final value is usually known without evaluating it again.
_RECENT = 8


@dataclass
class LBFGSRun:
    """Outcome of :func:`minimize_lbfgs`.

    Attributes:
        point: the final parameters (detached copies), or the last finite point when the final
            one did not evaluate to a finite value.
        value: the objective at ``point`` (``inf`` when no point was finite).
        evaluations: objective/gradient evaluations (line search included).
        problem: the first numerical problem met (``None`` if there was none).
        rolled_back: whether ``point`` is the last finite point rather than the final one.

    Example:
        >>> import torch
        >>> def f(p, with_grad):  # f(x) = (x - 1)², from x = 3: a finite run, nothing rolled back
        ...     return ((p[0] - 1) ** 2).sum(), [2 * (p[0] - 1)] if with_grad else None
        >>> run = minimize_lbfgs([torch.tensor([3.0], dtype=torch.float64)], f,
        ...                      line_search_fn="strong_wolfe")
        >>> isinstance(run, LBFGSRun), run.point[0].tolist(), run.value
        (True, [1.0], 0.0)
        >>> run.problem is None, run.rolled_back, run.evaluations > 0
        (True, False, True)
    """

    point: list[Tensor]
    value: float
    evaluations: int
    problem: str | None
    rolled_back: bool


def minimize_lbfgs(
    start: list[Tensor],
    evaluate: Evaluate,
    *,
    monitor: Monitor | None = None,
    **lbfgs_options: Any,
) -> LBFGSRun:
    """Minimise ``evaluate`` from ``start`` (copied, not modified) by one
    :class:`torch.optim.LBFGS` step with ``lbfgs_options`` (e.g. ``max_iter``,
    ``line_search_fn="strong_wolfe"``); ``monitor`` (see :data:`Monitor`) is told of each
    evaluation of the search.

    The final point's value is taken from the search's own evaluations when it evaluated that
    point (L-BFGS normally ends on one); otherwise one evaluation without gradient gives it (and
    one more the last finite point's, when the final point was not finite). Exceptions raised by
    ``evaluate`` propagate.

    Example:
        >>> import torch
        >>> def f(p, with_grad):  # f(x) = Σ (x - 2)², from x = 0
        ...     return ((p[0] - 2) ** 2).sum(), [2 * (p[0] - 2)] if with_grad else None
        >>> seen = []
        >>> run = minimize_lbfgs([torch.zeros(2, dtype=torch.float64)], f,
        ...                      monitor=lambda k, v: seen.append((k, v)),
        ...                      line_search_fn="strong_wolfe")
        >>> run.point[0].tolist(), run.value
        ([2.0, 2.0], 0.0)
        >>> seen[0], len(seen) == run.evaluations
        ((1, 8.0), True)
    """
    params = [t.detach().clone().requires_grad_(True) for t in start]
    last_finite = [t.detach().clone() for t in start]
    optimizer = torch.optim.LBFGS(params, **lbfgs_options)
    recent: deque[tuple[list[Tensor], float]] = deque(maxlen=_RECENT)
    evaluations = 0
    problem: str | None = None

    def here() -> list[Tensor]:
        return [p.detach() for p in params]

    def closure() -> Tensor:
        value = searched()
        if monitor is not None:
            monitor(evaluations, float(value))
        return value

    def searched() -> Tensor:
        nonlocal evaluations, problem
        evaluations += 1
        optimizer.zero_grad()
        evaluation = evaluate(here(), True)
        trouble = "the objective became NaN/inf"
        if evaluation is not None and bool(torch.isfinite(evaluation[0])):
            value, grads = evaluation
            if grads is None:
                raise ValueError("evaluate: a finite value without the gradient asked for")
            if all(bool(torch.isfinite(g).all()) for g in grads):
                for keep, p, g in zip(last_finite, params, grads, strict=True):
                    p.grad = g.detach().to(p).contiguous()  # L-BFGS views it flat
                    keep.copy_(p.detach())
                recent.append(([p.detach().clone() for p in params], float(value)))
                return value.detach().reshape(())
            trouble = "the gradient became NaN/inf"
        if problem is None:
            problem = trouble
        for p in params:
            p.grad = torch.zeros_like(p)
        return torch.tensor(math.inf, dtype=params[0].dtype)

    def value_here() -> float:
        point = here()
        for seen, value in reversed(recent):
            if all(torch.equal(a, b) for a, b in zip(seen, point, strict=True)):
                return value
        with torch.no_grad():
            evaluation = evaluate(point, False)
        return math.inf if evaluation is None else float(evaluation[0])

    optimizer.step(closure)
    value = value_here()
    rolled_back = not math.isfinite(value)
    if rolled_back:
        with torch.no_grad():
            for keep, p in zip(last_finite, params, strict=True):
                p.copy_(keep)
        value = value_here()
    return LBFGSRun(
        [p.detach().clone() for p in params],
        value if math.isfinite(value) else math.inf,
        evaluations,
        problem,
        rolled_back,
    )
