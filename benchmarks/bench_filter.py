"""Time per step of the run-time safety filter (1, 4, 16 constraints) and of GP-MPC.

Set-up: a GP (``n`` transitions, default 200) fitted to random rollouts of
``SafePilco/ObstacleNavigation-v0`` (state dim 4, action dim 2). The filter is called on the
states of random-policy rollouts with random proposals; ``K`` constraints are ``K`` circular
obstacles of radius 0.2-0.5 m centred near visited states (horizon 1: ``K`` rows in the QP). The
time of one :meth:`SafetyFilter.filter` call includes the GP prediction and its autograd
Jacobian, the linearisation, and the QP(s) when the proposal is not already safe; it is
reported over all calls and over the calls where the filter intervened (wall time), and as
process CPU time (less sensitive to other processes on a shared machine). GP-MPC: horizon 10,
3 sequential-linearisation iterations, the obstacle task from the origin to (4, 4).

    python benchmarks/bench_filter.py [--calls 400] [--threads 1] [--n 200] [--out FILE]

Prints a table and writes JSON (default ``benchmarks/results/filter.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def _percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e3
    if a.size == 0:
        return {"median_ms": float("nan"), "p99_ms": float("nan"), "count": 0}
    return {
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "count": int(a.size),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--calls", type=int, default=400)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--n", type=int, default=200, help="GP training transitions")
    parser.add_argument("--mpc-steps", type=int, default=40)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "filter.json"
    )
    args = parser.parse_args()

    import gymnasium as gym
    import safe_pilco_envs  # noqa: F401
    import torch

    from safe_pilco.experiment.rollout import random_policy, rollout, training_pairs
    from safe_pilco.models import MGPR
    from safe_pilco.policy.features import StateFeatures
    from safe_pilco.safety.constraints import EllipsoidObstacle
    from safe_pilco.safety.filter import SafetyFilter
    from safe_pilco.safety.mpc import GPMPC
    from safe_pilco.transforms import StateNormalizer

    torch.set_num_threads(args.threads)
    env = gym.make("SafePilco/ObstacleNavigation-v0")
    episodes = []
    while sum(e.length for e in episodes) < args.n:
        i = len(episodes)
        episodes.append(
            rollout(env, random_policy(env.action_space, np.random.default_rng(i)), 40, seed=i)
        )
    X, Y = training_pairs(episodes, StateNormalizer.identity(4), StateFeatures(4))
    X, Y = X[: args.n], Y[: args.n]
    model = MGPR(X, Y)
    model.fit(restarts=1, maxiter=60, seed=0)
    bounds = (env.action_space.low, env.action_space.high)

    # states from random rollouts, random proposals
    rng = np.random.default_rng(123)
    states = np.concatenate([e.states[:-1] for e in episodes])
    picks = rng.integers(0, len(states), size=args.calls)
    proposals = rng.uniform(-1, 1, size=(args.calls, 2))

    rows = []
    for K in (1, 4, 16):
        crng = np.random.default_rng(K)
        centres = states[crng.integers(0, len(states), size=K), :2] + crng.normal(0, 0.3, (K, 2))
        obstacles = [EllipsoidObstacle.circle(c, crng.uniform(0.2, 0.5), [0, 1]) for c in centres]
        filt = SafetyFilter(model, obstacles, 0.95, bounds)
        for j in range(10):  # warm-up
            filt.filter(states[picks[j]], proposals[j])
        all_t, hit_t, cpu_t, statuses = [], [], [], []
        for j in range(args.calls):
            c0, t0 = time.process_time(), time.perf_counter()
            result = filt.filter(states[picks[j]], proposals[j])
            dt = time.perf_counter() - t0
            all_t.append(dt)
            cpu_t.append(time.process_time() - c0)
            statuses.append(result.status)
            if result.intervened:
                hit_t.append(dt)
        rows.append(
            {
                "constraints": K,
                "all": _percentiles(all_t),
                "intervened": _percentiles(hit_t),
                "cpu": _percentiles(cpu_t),
                "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
            }
        )

    mpc = GPMPC(
        model,
        [EllipsoidObstacle.circle([2.0, 2.0], 0.8, [0, 1])],
        [4.0, 4.0, 0.0, 0.0],
        [1.0, 1.0, 0.1, 0.1],
        [0.05, 0.05],
        bounds,
        horizon=10,
        iterations=3,
    )
    mpc_t, mpc_cpu, mpc_solved = [], [], 0

    def policy(state: np.ndarray) -> np.ndarray:
        nonlocal mpc_solved
        c0 = time.process_time()
        result = mpc.plan(state)
        mpc_cpu.append(time.process_time() - c0)
        mpc_t.append(result.seconds)
        mpc_solved += result.status == "solved"
        return result.action

    ep = rollout(env, policy, args.mpc_steps, seed=0)
    mpc_row = {
        "horizon": 10,
        "iterations": 3,
        **_percentiles(mpc_t),
        "cpu": _percentiles(mpc_cpu),
        "solved": mpc_solved,
        "violations": int(ep.violations.sum()),
    }
    env.close()

    print(
        f"SafetyFilter.filter per call (n = {args.n}, D = 4, F = 2, {args.threads} thread(s), "
        f"{args.calls} calls; load average {os.getloadavg()[0]:.2f})"
    )
    print(
        "| constraints | median (all) | p99 (all) | median (intervened) | p99 (intervened) "
        "| median CPU (all) | p99 CPU (all) | statuses |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        a, h, c = r["all"], r["intervened"], r["cpu"]
        print(
            f"| {r['constraints']} | {a['median_ms']:.2f} ms | {a['p99_ms']:.2f} ms | "
            f"{h['median_ms']:.2f} ms | {h['p99_ms']:.2f} ms | {c['median_ms']:.2f} ms | "
            f"{c['p99_ms']:.2f} ms | {r['statuses']} |"
        )
    print(
        f"GP-MPC (H = 10, 3 iterations) per step: median {mpc_row['median_ms']:.1f} ms, "
        f"p99 {mpc_row['p99_ms']:.1f} ms (CPU: median {mpc_row['cpu']['median_ms']:.1f} ms, "
        f"p99 {mpc_row['cpu']['p99_ms']:.1f} ms) over {mpc_row['count']} steps "
        f"({mpc_row['solved']} solved, {mpc_row['violations']} violations)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "filter": rows,
        "mpc": mpc_row,
        "n": args.n,
        "threads": args.threads,
        "calls": args.calls,
        "load_average_1min": os.getloadavg()[0],
        "machine": platform.platform(),
        "processor": platform.processor(),
        "torch": torch.__version__,
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
