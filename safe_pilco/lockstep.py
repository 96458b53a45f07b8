"""L-BFGS on several independent problems in lockstep, their evaluations gathered into one call.

Each problem ``r`` (a policy restart, say) keeps its own parameters and its own
:class:`torch.optim.LBFGS`: its own curvature history, step lengths and strong-Wolfe line
search. It therefore takes exactly the path it would take alone. Only the evaluations are
shared: whenever every unfinished problem waits for an objective value, one call

    ``evaluate(indices, points, with_grad) -> [(value, grads) | None, ...]``

computes them all, e.g. in one batched propagation of ``len(indices)`` controllers. Problems
finish at different times; later calls carry only the unfinished ones.

The optimisers run in worker threads that take turns with the calling thread, one running at a
time: ``evaluate`` runs in the calling thread while every worker waits, so it may build and
differentiate autograd graphs as usual. One problem runs in the calling thread without workers.

Numerical trouble is handled per problem. An evaluation that is ``None`` (the caller could not
evaluate that point), non-finite, or has a non-finite gradient is reported to that problem's
line search as ``+inf`` with a zero gradient, so the search backs off. Each problem keeps its
last point with a finite value and gradient, and returns to it when its final point is not
finite.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

#: One problem's evaluation: the objective (a 0-dim tensor) and, when asked for, its gradient
#: with respect to each parameter (same shapes); ``None`` when the point could not be evaluated.
Evaluation = tuple[Tensor, list[Tensor] | None] | None

#: ``evaluate(indices, points, with_grad)``: ``points[j]`` holds the parameters of problem
#: ``indices[j]``; returns one :data:`Evaluation` per index, in order. Must not modify ``points``.
Evaluator = Callable[[list[int], list[list[Tensor]], bool], Sequence[Evaluation]]


@dataclass
class LockstepRun:
    """Outcome of one problem.

    Attributes:
        point: the final parameters (detached copies), or the last finite point when the final
            one did not evaluate to a finite value.
        value: the objective at ``point`` (``inf`` when no point was finite).
        evaluations: objective/gradient evaluations of this problem (line search included).
        problem: the first numerical problem met (``None`` if there was none).
        rolled_back: whether ``point`` is the last finite point rather than the final one.
    """

    point: list[Tensor]
    value: float
    evaluations: int
    problem: str | None
    rolled_back: bool


@dataclass
class LockstepResult:
    """Outcome of :func:`lockstep_lbfgs`: one :class:`LockstepRun` per problem, and ``calls``,
    the number of gradient calls of ``evaluate`` (each gathering every unfinished problem)."""

    runs: list[LockstepRun]
    calls: int


#: How many recent finite evaluations each problem remembers (see :func:`_known_value`).
_RECENT = 8


class _Stopped(Exception):
    """Raised inside a worker's closure when the search is being abandoned."""


class _Problem:
    """One problem's parameters, optimiser and bookkeeping."""

    def __init__(self, start: Sequence[Tensor], options: dict[str, Any]) -> None:
        self.params = [t.detach().clone().requires_grad_(True) for t in start]
        self.last_finite = [t.detach().clone() for t in start]
        self.optimizer = torch.optim.LBFGS(self.params, **options)
        self.evaluations = 0
        self.problem: str | None = None
        # the last few finite evaluations, (point, value): L-BFGS ends on a point its line
        # search evaluated, so the final value is usually known without evaluating it again
        self.recent: deque[tuple[list[Tensor], float]] = deque(maxlen=_RECENT)

    def point(self) -> list[Tensor]:
        return [p.detach() for p in self.params]

    def absorb(self, evaluation: Evaluation) -> Tensor:
        """The value handed to L-BFGS for ``evaluation``, the gradients set on the parameters."""
        problem = "the objective became NaN/inf"
        if evaluation is not None and bool(torch.isfinite(evaluation[0])):
            value, grads = evaluation
            if grads is None or len(grads) != len(self.params):
                raise ValueError(
                    f"evaluate: expected {len(self.params)} gradients per problem, got "
                    f"{None if grads is None else len(grads)}"
                )
            if all(bool(torch.isfinite(g).all()) for g in grads):
                for keep, p, g in zip(self.last_finite, self.params, grads, strict=True):
                    if g.shape != p.shape:
                        raise ValueError(
                            f"evaluate: a gradient of shape {tuple(g.shape)} for a parameter "
                            f"of shape {tuple(p.shape)}"
                        )
                    p.grad = g.detach().to(p).contiguous()  # L-BFGS views it flat
                    keep.copy_(p.detach())
                self.recent.append(([p.detach().clone() for p in self.params], float(value)))
                return value.detach().reshape(())
            problem = "the gradient became NaN/inf"
        if self.problem is None:
            self.problem = problem
        for p in self.params:
            p.grad = torch.zeros_like(p)
        return torch.tensor(math.inf, dtype=self.params[0].dtype)


def lockstep_lbfgs(
    starts: Sequence[Sequence[Tensor]], evaluate: Evaluator, **lbfgs_options: Any
) -> LockstepResult:
    """Minimise ``len(starts)`` independent objectives, each by its own L-BFGS, in lockstep.

    Args:
        starts: the starting parameters of each problem (a list of tensors per problem; they are
            copied, not modified).
        evaluate: the :data:`Evaluator`, always called in the calling thread.
        lbfgs_options: keyword arguments of :class:`torch.optim.LBFGS` (the same for every
            problem), e.g. ``max_iter``, ``line_search_fn="strong_wolfe"``.

    Returns:
        :class:`LockstepResult`. Each run is what the same L-BFGS run alone on its problem would
        return, given the same evaluations. A final point's value is taken from the search when
        it evaluated that point (L-BFGS normally ends on one); otherwise one call without
        gradients evaluates the final points still unknown (and one more the last finite points
        of the problems whose final point was not finite).

    Exceptions raised by ``evaluate`` or inside an optimiser stop every problem and propagate.
    """
    if len(starts) == 0:
        raise ValueError("starts: expected at least one problem, got none")
    problems = [_Problem(start, lbfgs_options) for start in starts]
    if len(problems) == 1:
        calls = _run_alone(problems[0], evaluate)
    else:
        calls = _run_in_lockstep(problems, evaluate)
    return LockstepResult(_finish(problems, evaluate), calls)


def _checked(outs: Sequence[Evaluation], expected: int) -> Sequence[Evaluation]:
    if len(outs) != expected:
        raise ValueError(f"evaluate: expected {expected} evaluations, got {len(outs)}")
    return outs


def _run_alone(problem: _Problem, evaluate: Evaluator) -> int:
    def closure() -> Tensor:
        problem.evaluations += 1
        problem.optimizer.zero_grad()
        return problem.absorb(_checked(evaluate([0], [problem.point()], True), 1)[0])

    problem.optimizer.step(closure)
    return problem.evaluations


class _Baton:
    """Turn-taking of the workers and the evaluating thread.

    Exactly one of them runs at a time: the one holding the baton. The evaluating thread hands
    it to the first worker of a round; each worker runs its L-BFGS until it needs its next value
    (or finishes) and hands it on to the next worker of the round, the last one back to the
    evaluating thread. So the workers never contend for the GIL: waking them all at once made
    each of their small torch operations a thread switch (1-4 ms per round of four, measured).
    Everything here is read and written only by the baton's holder (the semaphores order it).
    """

    def __init__(self, count: int) -> None:
        self.turn = [threading.Semaphore(0) for _ in range(count)]
        self.home = threading.Semaphore(0)  # the evaluating thread's turn
        self.queue: deque[int] = deque()  # the round's workers still to run
        self.waiting: dict[int, list[Tensor]] = {}
        self.answers: dict[int, Evaluation] = {}
        self.running = set(range(count))
        self.stop = False
        self.failure: BaseException | None = None

    def pass_on(self) -> None:
        """Hand the baton to the round's next worker, or back to the evaluating thread."""
        if self.queue and not self.stop:
            self.turn[self.queue.popleft()].release()
        else:
            self.home.release()


def _run_in_lockstep(problems: list[_Problem], evaluate: Evaluator) -> int:
    baton = _Baton(len(problems))

    def closure_of(r: int) -> Callable[[], Tensor]:
        problem = problems[r]

        def closure() -> Tensor:
            problem.evaluations += 1
            problem.optimizer.zero_grad()
            baton.waiting[r] = problem.point()
            baton.pass_on()
            baton.turn[r].acquire()
            if baton.stop:
                raise _Stopped
            return problem.absorb(baton.answers.pop(r))

        return closure

    def work(r: int) -> None:
        baton.turn[r].acquire()
        try:
            if not baton.stop:
                problems[r].optimizer.step(closure_of(r))
        except _Stopped:
            return
        except BaseException as exc:  # handed to the evaluating thread, which re-raises it
            baton.failure = exc
            baton.stop = True
        baton.running.discard(r)
        baton.pass_on()

    workers = [
        threading.Thread(target=work, args=(r,), name=f"lockstep-lbfgs-{r}", daemon=True)
        for r in range(len(problems))
    ]
    for worker in workers:
        worker.start()
    calls = 0
    try:
        baton.queue.extend(range(len(problems)))
        while True:
            baton.pass_on()
            baton.home.acquire()
            if baton.stop or not baton.running:
                break
            indices = sorted(baton.waiting)
            points = [baton.waiting.pop(r) for r in indices]
            outs = _checked(evaluate(indices, points, True), len(indices))
            calls += 1
            baton.answers.update(zip(indices, outs, strict=True))
            baton.queue.extend(indices)
    finally:
        # every live worker waits for its turn now: wake them all to stop (a no-op for the
        # workers that finished)
        baton.stop = True
        for turn in baton.turn:
            turn.release()
        for worker in workers:
            worker.join()
    if baton.failure is not None:
        raise baton.failure
    return calls


def _known_value(problem: _Problem) -> float | None:
    """The value of ``problem``'s current point if one of its recent evaluations was there."""
    point = problem.point()
    for seen, value in reversed(problem.recent):
        if all(torch.equal(a, b) for a, b in zip(seen, point, strict=True)):
            return value
    return None


def _finish(problems: list[_Problem], evaluate: Evaluator) -> list[LockstepRun]:
    """The final points' values (evaluated unless already known); return to the last finite
    point where the final one is not finite."""
    finals = _current_values(problems, list(range(len(problems))), evaluate)
    bad = [r for r, value in enumerate(finals) if not math.isfinite(value)]
    for r in bad:
        with torch.no_grad():
            for keep, p in zip(problems[r].last_finite, problems[r].params, strict=True):
                p.copy_(keep)
    for r, value in zip(bad, _current_values(problems, bad, evaluate), strict=True):
        finals[r] = value
    return [
        LockstepRun(
            [t.clone() for t in p.point()],
            finals[r] if math.isfinite(finals[r]) else math.inf,
            p.evaluations,
            p.problem,
            r in bad,
        )
        for r, p in enumerate(problems)
    ]


def _current_values(
    problems: list[_Problem], indices: list[int], evaluate: Evaluator
) -> list[float]:
    """The values at the current points of ``problems[indices]``: known ones reused, the
    others evaluated in one call without gradients (``inf`` where not evaluable)."""
    values = [_known_value(problems[r]) for r in indices]
    unknown = [j for j, value in enumerate(values) if value is None]
    if unknown:
        rows = [indices[j] for j in unknown]
        with torch.no_grad():
            outs = _checked(evaluate(rows, [problems[r].point() for r in rows], False), len(rows))
        for j, out in zip(unknown, outs, strict=True):
            values[j] = math.inf if out is None else float(out[0])
    return [math.inf if v is None else v for v in values]
