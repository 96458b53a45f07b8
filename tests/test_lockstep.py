"""Lockstep L-BFGS: each problem must follow the path of its own L-BFGS run alone."""

from __future__ import annotations

import itertools
import math
import threading

import pytest
import torch

from safe_pilco.lockstep import lockstep_lbfgs

DT = torch.float64
OPTIONS = {"lr": 1.0, "max_iter": 25, "line_search_fn": "strong_wolfe", "history_size": 10}


def rosenbrock(x: torch.Tensor, scale: float) -> torch.Tensor:
    return (1.0 - x[0]) ** 2 + scale * (x[1] - x[0] ** 2) ** 2


# Different scales and starts: the problems need different numbers of evaluations.
SCALES = [1.0, 10.0, 100.0]
STARTS = [[-1.2, 1.0], [0.5, -0.5], [2.0, 2.0]]


def alone(start: list[float], scale: float) -> tuple[torch.Tensor, int]:
    """The reference: torch's L-BFGS on one problem, nothing shared."""
    x = torch.tensor(start, dtype=DT, requires_grad=True)
    opt = torch.optim.LBFGS([x], **OPTIONS)
    count = 0

    def closure() -> torch.Tensor:
        nonlocal count
        count += 1
        opt.zero_grad()
        value = rosenbrock(x, scale)
        value.backward()
        return value.detach()

    opt.step(closure)
    return x.detach(), count


def evaluator(calls: list[list[int]], threads: list[threading.Thread], fail_when=None):
    def evaluate(indices, points, with_grad):
        threads.append(threading.current_thread())
        if with_grad:
            calls.append(list(indices))
        out = []
        for r, (x,) in zip(indices, points, strict=True):
            if fail_when is not None and fail_when(r, x):
                out.append(None)
                continue
            x = x.clone().requires_grad_(True)
            value = rosenbrock(x, SCALES[r])
            grads = list(torch.autograd.grad(value, [x])) if with_grad else None
            out.append((value.detach(), grads))
        return out

    return evaluate


def test_each_problem_follows_its_own_lbfgs_path_exactly():
    calls: list[list[int]] = []
    threads: list[threading.Thread] = []
    starts = [[torch.tensor(s, dtype=DT)] for s in STARTS]
    before = [s[0].clone() for s in starts]
    result = lockstep_lbfgs(starts, evaluator(calls, threads), **OPTIONS)
    counts = []
    for r, run in enumerate(result.runs):
        x, count = alone(STARTS[r], SCALES[r])
        assert torch.equal(run.point[0], x)
        assert run.evaluations == count
        assert run.value == float(rosenbrock(x, SCALES[r]))
        assert run.problem is None
        counts.append(count)
    assert len(set(counts)) > 1  # the problems really finish at different times
    # every call gathers all unfinished problems: the first holds all, later ones shrink
    assert calls[0] == [0, 1, 2]
    assert result.calls == len(calls) == max(counts)
    assert all(set(b) <= set(a) for a, b in itertools.pairwise(calls))
    for r in range(3):
        assert sum(r in c for c in calls) == counts[r]
    # evaluate always runs in the calling thread; the starts are not modified
    assert all(t is threading.current_thread() for t in threads)
    # L-BFGS ended each problem on a point it had evaluated: no evaluation without gradients
    assert len(threads) == len(calls)
    for s, b in zip(starts, before, strict=True):
        assert torch.equal(s[0], b)


def test_one_problem_runs_without_worker_threads():
    threads: list[threading.Thread] = []
    counts: list[int] = []

    def evaluate(indices, points, with_grad):
        counts.append(threading.active_count())
        return evaluator([], threads)(indices, points, with_grad)

    before = threading.active_count()
    result = lockstep_lbfgs([[torch.tensor(STARTS[2], dtype=DT)]], evaluate, **OPTIONS)
    x, count = alone(STARTS[2], SCALES[0])  # the only problem is problem 0 to ``evaluate``
    assert torch.equal(result.runs[0].point[0], x) and result.runs[0].evaluations == count
    assert set(counts) == {before}


def test_a_failing_problem_backs_off_alone():
    """Problem 1 cannot be evaluated beyond x0 > 0.8: it backs off and reports it; the other
    problems are untouched."""
    seen: list[torch.Tensor] = []

    def fail_when(r: int, x: torch.Tensor) -> bool:
        if r != 1:
            return False
        if float(x[0]) > 0.8:
            return True
        seen.append(x.clone())
        return False

    starts = [[torch.tensor(s, dtype=DT)] for s in STARTS]
    result = lockstep_lbfgs(starts, evaluator([], [], fail_when), **OPTIONS)
    for r in (0, 2):
        x, count = alone(STARTS[r], SCALES[r])
        assert torch.equal(result.runs[r].point[0], x) and result.runs[r].evaluations == count
    failed = result.runs[1]
    assert failed.problem == "the objective became NaN/inf"
    assert float(failed.point[0][0]) <= 0.8 and math.isfinite(failed.value)
    assert any(torch.equal(failed.point[0], s) for s in seen)


def test_a_non_finite_gradient_is_reported_and_the_final_point_is_finite():
    def evaluate(indices, points, with_grad):
        out = []
        for r, (x,) in zip(indices, points, strict=True):
            x = x.clone().requires_grad_(True)
            value = rosenbrock(x, SCALES[r])
            grad = torch.autograd.grad(value, [x])[0] if with_grad else None
            if with_grad and r == 0 and float(x.detach()[1]) > 1.1:
                grad = grad * math.nan
            out.append((value.detach(), None if grad is None else [grad]))
        return out

    starts = [[torch.tensor(s, dtype=DT)] for s in STARTS[:2]]
    result = lockstep_lbfgs(starts, evaluate, **OPTIONS)
    assert result.runs[0].problem == "the gradient became NaN/inf"
    assert bool(result.runs[0].point[0].isfinite().all())
    assert result.runs[1].problem is None


def test_errors_stop_every_problem_and_leave_no_thread():
    before = threading.active_count()
    calls = 0

    def broken(indices, points, with_grad):
        nonlocal calls
        calls += 1
        if calls == 3:
            raise RuntimeError("evaluation broke")
        return evaluator([], [])(indices, points, with_grad)

    starts = [[torch.tensor(s, dtype=DT)] for s in STARTS]
    with pytest.raises(RuntimeError, match="evaluation broke"):
        lockstep_lbfgs(starts, broken, **OPTIONS)
    assert threading.active_count() == before

    def short(indices, points, with_grad):
        return evaluator([], [])(indices, points, with_grad)[:-1]

    with pytest.raises(ValueError, match="expected 3 evaluations, got 2"):
        lockstep_lbfgs(starts, short, **OPTIONS)
    assert threading.active_count() == before

    def wrong_shape(indices, points, with_grad):
        return [(torch.tensor(1.0, dtype=DT), [torch.zeros(3, dtype=DT)]) for _ in indices]

    with pytest.raises(
        ValueError, match=r"gradient of shape \(3,\) for a parameter of shape \(2,\)"
    ):
        lockstep_lbfgs(starts, wrong_shape, **OPTIONS)
    assert threading.active_count() == before
    with pytest.raises(ValueError, match="starts: expected at least one problem"):
        lockstep_lbfgs([], broken, **OPTIONS)


def test_non_contiguous_gradients_are_accepted():
    """autograd may hand back strided gradients (e.g. a transposed view); L-BFGS views them
    flat, so they must be laid out like the parameters."""
    target = torch.tensor([[1.0, -2.0], [0.5, 3.0]], dtype=DT)

    def evaluate(indices, points, with_grad):
        out = []
        for (x,) in points:
            value = ((x - target) ** 2).sum()
            grad = (2.0 * (x - target)).T.contiguous().T  # same values, column-major
            assert not grad.is_contiguous()
            out.append((value, [grad] if with_grad else None))
        return out

    starts = [[torch.zeros(2, 2, dtype=DT)], [torch.ones(2, 2, dtype=DT)]]
    result = lockstep_lbfgs(starts, evaluate, **OPTIONS)
    for run in result.runs:
        torch.testing.assert_close(run.point[0], target, rtol=0, atol=1e-9)
        assert run.problem is None


def test_a_problem_ending_on_a_non_finite_point_returns_to_its_last_finite_one():
    """From its 4th evaluation on, problem 0 is never finite again: the search backs off and
    ends on a finite point it evaluated, and the value reported is that point's."""
    calls = 0
    finite_points: list[torch.Tensor] = []

    def evaluate(indices, points, with_grad):
        nonlocal calls
        out = []
        for r, (x,) in zip(indices, points, strict=True):
            if r == 0 and with_grad:
                calls += 1
            if (
                r == 0
                and (calls > 3 or not with_grad)
                and not any(torch.equal(x, s) for s in finite_points)
            ):
                out.append((torch.tensor(math.nan, dtype=DT), None))
                continue
            x = x.clone().requires_grad_(True)
            value = rosenbrock(x, SCALES[r])
            if r == 0:
                finite_points.append(x.detach().clone())
            out.append((value.detach(), list(torch.autograd.grad(value, [x]))))
        return out

    starts = [[torch.tensor(s, dtype=DT)] for s in STARTS[:2]]
    result = lockstep_lbfgs(starts, evaluate, **OPTIONS)
    run = result.runs[0]
    assert run.problem == "the objective became NaN/inf"
    assert any(torch.equal(run.point[0], s) for s in finite_points[:3])
    assert run.value == float(rosenbrock(run.point[0], SCALES[0]))
    assert not result.runs[1].rolled_back and result.runs[1].problem is None


def test_a_non_finite_final_point_is_rolled_back():
    """Where L-BFGS stops on a point that is not finite (and not known from the search), the
    run returns the last finite point and its value."""
    from safe_pilco.lockstep import _finish, _Problem

    finite, broken = torch.tensor([0.5, 0.5], dtype=DT), torch.tensor([math.nan, 0.0], dtype=DT)
    problem = _Problem([finite], OPTIONS)
    with torch.no_grad():
        problem.params[0].copy_(broken)
    asked: list[torch.Tensor] = []

    def evaluate(indices, points, with_grad):
        assert not with_grad
        asked.extend(x.clone() for (x,) in points)
        return [(rosenbrock(x, 1.0), None) for (x,) in points]

    (run,) = _finish([problem], evaluate)
    assert run.rolled_back and torch.equal(run.point[0], finite)
    assert run.value == float(rosenbrock(finite, 1.0))
    assert len(asked) == 2 and torch.equal(asked[1], finite)
