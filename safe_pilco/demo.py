"""A short PILCO demonstration on a toy system (damped point mass driven to a target).

It shows the whole cycle on a system whose dynamics are known here in closed form: random
rollouts, a GP dynamics model fitted to ``Δx = x_t - x_{t-1}``, policy search through the
moment-matched long-term prediction, and roll-outs of the learned controller on the true system.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from .models import MGPR
from .moments import fused
from .pilco import PILCO
from .policy.controllers import RBFController
from .policy.costs import SaturatingCost

#: Toy system: a point mass on a line with viscous friction, state (position m, velocity m/s),
#: force u in [-1, 1] N, mass 1 kg, friction 0.5 N s/m, time step 0.1 s (exact discretisation of
#: the linear ODE under a zero-order hold is not needed: 10 Euler sub-steps are accurate enough).
DT, FRICTION, SUBSTEPS = 0.1, 0.5, 10
START, TARGET = (-1.0, 0.0), (1.0, 0.0)


def toy_step(x: Tensor, u: Tensor) -> Tensor:
    """Next state of the toy system for ``x: (..., 2)`` and ``u: (..., 1)``."""
    h = DT / SUBSTEPS
    pos, vel = x[..., 0], x[..., 1]
    for _ in range(SUBSTEPS):
        pos, vel = pos + h * vel, vel + h * (u[..., 0] - FRICTION * vel)
    return torch.stack([pos, vel], dim=-1)


@dataclass
class DemoEpisode:
    kind: str
    realised_cost: float
    predicted_cost: float | None
    final_position: float


def _rollout(
    policy, x0: Tensor, horizon: int, cost: SaturatingCost
) -> tuple[Tensor, Tensor, float]:
    xs, us = [x0], []
    x = x0
    for _ in range(horizon):
        u = policy(x)
        us.append(u)
        x = toy_step(x, u)
        xs.append(x)
    states = torch.stack(xs)
    realised = float(cost.value(states[1:]).sum())
    return states, torch.stack(us), realised


def run_demo(
    *,
    seed: int = 0,
    horizon: int = 25,
    random_rollouts: int = 2,
    iterations: int = 3,
    verbose: bool = True,
) -> list[DemoEpisode]:
    """Run the demonstration and return one record per episode."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    dtype = torch.float64
    m0 = torch.tensor(START, dtype=dtype)
    S0 = 0.01 * torch.eye(2, dtype=dtype)
    cost = SaturatingCost(torch.tensor(TARGET, dtype=dtype), torch.tensor([4.0, 0.25], dtype=dtype))
    say = print if verbose else (lambda *a, **k: None)
    episodes: list[DemoEpisode] = []
    inputs, targets = [], []

    def record(states: Tensor, actions: Tensor) -> None:
        inputs.append(torch.cat([states[:-1], actions], dim=-1))
        targets.append(states[1:] - states[:-1])

    for r in range(random_rollouts):
        x0 = m0 + 0.1 * torch.randn(2, generator=gen, dtype=dtype)
        states, actions, realised = _rollout(
            lambda x: 2.0 * torch.rand(1, generator=gen, dtype=dtype) - 1.0, x0, horizon, cost
        )
        record(states, actions)
        episodes.append(DemoEpisode("random", realised, None, float(states[-1, 0])))
        say(f"random rollout {r + 1}: realised cost {realised:.2f} (sum over {horizon} steps)")

    controller = RBFController(
        2, 1, 10, max_action=1.0, initial_mean=m0, initial_cov=S0, generator=gen
    )
    model = MGPR(torch.cat(inputs), torch.cat(targets))
    pilco = PILCO(model, controller, cost, horizon, m0, S0)
    if iterations > 0:
        fused.load_announced(say)  # before the first policy search
    for it in range(iterations):
        t0 = time.perf_counter()
        fit = pilco.optimize_models(restarts=2, seed=seed + it)
        t1 = time.perf_counter()
        search = pilco.optimize_policy(maxiter=40, restarts=2 if it == 0 else 1, seed=seed + it)
        t2 = time.perf_counter()
        with torch.no_grad():
            predicted, _ = pilco.expected_cost(return_variance=True)
            x0 = m0 + 0.1 * torch.randn(2, generator=gen, dtype=dtype)
            states, actions, realised = _rollout(controller, x0, horizon, cost)
        record(states, actions)
        model.set_data(torch.cat(inputs), torch.cat(targets))
        episodes.append(DemoEpisode("learned", realised, float(predicted), float(states[-1, 0])))
        lml = ", ".join(f"{v:.1f}" for v in fit.log_marginal_likelihood.tolist())
        say(
            f"iteration {it + 1}: GP fit {t1 - t0:.1f} s (log evidence {lml}); policy search "
            f"{t2 - t1:.1f} s, {search.evaluations} evaluations; predicted cost {float(predicted):.2f}, "
            f"realised {realised:.2f}; final position {float(states[-1, 0]):+.2f} (target {TARGET[0]:+.1f})"
        )
    return episodes
