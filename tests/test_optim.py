"""L-BFGS with rollback (safe_pilco.optim): torch's L-BFGS path, and the numerical guards."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from safe_pilco.optim import Evaluation, minimize_lbfgs

DT = torch.float64
OPTIONS = {"lr": 1.0, "max_iter": 25, "line_search_fn": "strong_wolfe", "history_size": 10}
pytestmark = pytest.mark.usefixtures("single_thread")


def rosenbrock(x: Tensor, scale: float) -> Tensor:
    return (1.0 - x[0]) ** 2 + scale * (x[1] - x[0] ** 2) ** 2


# Different scales and starts: the problems need different numbers of evaluations.
PROBLEMS = [([-1.2, 1.0], 1.0), ([0.5, -0.5], 10.0), ([2.0, 2.0], 100.0)]


def alone(start: list[float], scale: float) -> tuple[Tensor, int]:
    """The reference: torch's L-BFGS on the problem, without any guard."""
    x = torch.tensor(start, dtype=DT, requires_grad=True)
    opt = torch.optim.LBFGS([x], **OPTIONS)
    count = 0

    def closure() -> Tensor:
        nonlocal count
        count += 1
        opt.zero_grad()
        value = rosenbrock(x, scale)
        value.backward()
        return value.detach()

    opt.step(closure)
    return x.detach(), count


def evaluator(scale: float, asked: list[bool] | None = None, fail_when=None):
    """``evaluate`` of the Rosenbrock problem; ``asked`` records ``with_grad`` of each call,
    ``fail_when(x)`` marks the points that cannot be evaluated."""

    def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
        if asked is not None:
            asked.append(with_grad)
        (x,) = point
        if fail_when is not None and fail_when(x):
            return None
        x = x.clone().requires_grad_(True)
        value = rosenbrock(x, scale)
        return value.detach(), list(torch.autograd.grad(value, [x])) if with_grad else None

    return evaluate


@pytest.mark.parametrize(("start", "scale"), PROBLEMS)
def test_the_run_follows_torchs_lbfgs_exactly(start: list[float], scale: float) -> None:
    asked: list[bool] = []
    begin = torch.tensor(start, dtype=DT)
    run = minimize_lbfgs([begin], evaluator(scale, asked), **OPTIONS)
    x, count = alone(start, scale)
    assert torch.equal(run.point[0], x)
    assert run.evaluations == count
    assert run.value == float(rosenbrock(x, scale))
    assert run.problem is None and not run.rolled_back
    # L-BFGS ended on a point it had evaluated: no evaluation without gradient
    assert asked == [True] * count
    assert torch.equal(begin, torch.tensor(start, dtype=DT))  # the start is not modified


def test_a_point_that_cannot_be_evaluated_makes_the_search_back_off() -> None:
    """The objective cannot be evaluated beyond x0 > 0.8: the search backs off, reports it and
    ends on a finite point it evaluated."""
    seen: list[Tensor] = []

    def fail_when(x: Tensor) -> bool:
        if float(x[0]) > 0.8:
            return True
        seen.append(x.clone())
        return False

    start, scale = PROBLEMS[1]
    run = minimize_lbfgs(
        [torch.tensor(start, dtype=DT)], evaluator(scale, fail_when=fail_when), **OPTIONS
    )
    assert run.problem == "the objective became NaN/inf"
    assert float(run.point[0][0]) <= 0.8 and math.isfinite(run.value)
    assert any(torch.equal(run.point[0], s) for s in seen)


def test_a_non_finite_gradient_is_reported_and_the_final_point_is_finite() -> None:
    def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
        x = point[0].clone().requires_grad_(True)
        value = rosenbrock(x, 1.0)
        if not with_grad:
            return value.detach(), None
        grad = torch.autograd.grad(value, [x])[0]
        if float(x.detach()[1]) > 1.1:
            grad = grad * math.nan
        return value.detach(), [grad]

    run = minimize_lbfgs([torch.tensor(PROBLEMS[0][0], dtype=DT)], evaluate, **OPTIONS)
    assert run.problem == "the gradient became NaN/inf"
    assert bool(run.point[0].isfinite().all())


def test_errors_of_evaluate_propagate() -> None:
    calls = 0

    def broken(point: list[Tensor], with_grad: bool) -> Evaluation:
        nonlocal calls
        calls += 1
        if calls == 3:
            raise RuntimeError("evaluation broke")
        return evaluator(1.0)(point, with_grad)

    start = [torch.tensor(PROBLEMS[0][0], dtype=DT)]
    with pytest.raises(RuntimeError, match="evaluation broke"):
        minimize_lbfgs(start, broken, **OPTIONS)

    def wrong_count(point: list[Tensor], with_grad: bool) -> Evaluation:
        return torch.tensor(1.0, dtype=DT), [torch.zeros(2, dtype=DT)] * 2

    with pytest.raises(ValueError, match="zip"):
        minimize_lbfgs(start, wrong_count, **OPTIONS)


def test_non_contiguous_gradients_are_accepted() -> None:
    """autograd may hand back strided gradients (e.g. a transposed view); L-BFGS views them
    flat, so they must be laid out like the parameters."""
    target = torch.tensor([[1.0, -2.0], [0.5, 3.0]], dtype=DT)

    def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
        (x,) = point
        grad = (2.0 * (x - target)).T.contiguous().T  # same values, column-major
        assert not grad.is_contiguous()
        return ((x - target) ** 2).sum(), [grad] if with_grad else None

    for start in (torch.zeros(2, 2, dtype=DT), torch.ones(2, 2, dtype=DT)):
        run = minimize_lbfgs([start], evaluate, **OPTIONS)
        torch.testing.assert_close(run.point[0], target, rtol=0, atol=1e-9)
        assert run.problem is None


def test_a_run_that_is_never_finite_again_ends_on_its_last_finite_point() -> None:
    """From its 4th evaluation on, the objective is NaN at every new point: the search backs
    off and ends on a finite point it evaluated, and the value reported is that point's."""
    calls = 0
    finite_points: list[Tensor] = []

    def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
        nonlocal calls
        (x,) = point
        calls += with_grad
        if (calls > 3 or not with_grad) and not any(torch.equal(x, s) for s in finite_points):
            return torch.tensor(math.nan, dtype=DT), None
        x = x.clone().requires_grad_(True)
        value = rosenbrock(x, 1.0)
        finite_points.append(x.detach().clone())
        return value.detach(), list(torch.autograd.grad(value, [x]))

    run = minimize_lbfgs([torch.tensor(PROBLEMS[0][0], dtype=DT)], evaluate, **OPTIONS)
    assert run.problem == "the objective became NaN/inf"
    assert any(torch.equal(run.point[0], s) for s in finite_points[:3])
    assert run.value == float(rosenbrock(run.point[0], 1.0))


def test_a_non_finite_final_point_is_rolled_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where L-BFGS stops on a point that is not finite (and not known from the search), the
    run returns the last finite point and its value."""

    def step_into_nan(self: torch.optim.LBFGS, closure) -> None:
        closure()
        with torch.no_grad():
            for group in self.param_groups:
                for p in group["params"]:
                    p.fill_(math.nan)

    monkeypatch.setattr(torch.optim.LBFGS, "step", step_into_nan)
    asked: list[tuple[bool, Tensor]] = []

    def evaluate(point: list[Tensor], with_grad: bool) -> Evaluation:
        asked.append((with_grad, point[0].clone()))
        return evaluator(1.0)(point, with_grad)

    start = torch.tensor([0.5, 0.5], dtype=DT)
    run = minimize_lbfgs([start], evaluate, **OPTIONS)
    assert run.rolled_back and torch.equal(run.point[0], start)
    assert run.value == float(rosenbrock(start, 1.0))
    assert run.problem is None and run.evaluations == 1
    # the NaN point was evaluated once, without gradient; the start's value was known
    assert [with_grad for with_grad, _ in asked] == [True, False]
    assert bool(asked[1][1].isnan().all())
