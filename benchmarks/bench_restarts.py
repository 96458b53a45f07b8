"""Throughput of batched against sequential policy restarts (``optimize_policy(batched=...)``).

Configuration as ``bench_propagation.py`` (state dim 4, action dim 1, RBF 50, T = 40, float64,
exact GP with n transitions). Two measurements per restart count R:

* ``eval``: one objective + gradient for R restarts, as R sequential ``expected_cost()`` +
  backward calls on single controllers against one call on a batch of R controllers;
* ``search``: ``PILCO.optimize_policy(maxiter, restarts=R)`` sequentially and batched (the same
  starting points; the batched search runs each restart's own L-BFGS in lockstep, so both do
  the same evaluations and reach the same costs up to rounding), with the wall time, the
  restart-evaluations, the best expected cost and the largest relative gap between the two
  modes' final restart costs.

Throughput is restart-evaluations per second. With two or more restart counts, the script also
prints the batch's marginal cost per added restart, ``(batched(R2) - batched(R1)) / (R2 - R1)``,
and the gain no batch size can pass at that cost: one sequential evaluation divided by it.

    python benchmarks/bench_restarts.py [--n 300] [--restarts 4] [--maxiter 20] [--threads 2]
        [--out FILE]

Prints a table and writes JSON (default ``benchmarks/results/restarts.json``).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import platform
import time
from pathlib import Path


def build(n: int, horizon: int):
    import torch

    from safe_pilco import MGPR, PILCO, RBFController, SaturatingCost

    gen = torch.Generator().manual_seed(0)
    D, F = 4, 1
    X = torch.randn(n, D + F, generator=gen, dtype=torch.float64)
    Y = 0.1 * torch.sin(X[:, :D] + X[:, D:]) + 0.01 * torch.randn(
        n, D, generator=gen, dtype=torch.float64
    )
    model = MGPR(
        X,
        Y,
        lengthscales=torch.full((D + F,), 1.5),
        signal_variance=torch.full((D,), 0.01),
        noise_variance=torch.full((D,), 1e-4),
    )
    controller = RBFController(D, F, 50, max_action=1.0, generator=gen)
    cost = SaturatingCost(torch.ones(D), torch.eye(D))
    return PILCO(
        model, controller, cost, horizon, torch.zeros(D), 0.01 * torch.eye(D, dtype=torch.float64)
    )


def time_evaluations(pilco, restarts: int, repeats: int) -> tuple[float, float]:
    """Median seconds of one objective + gradient for ``restarts`` restarts: (sequential, batched)."""
    import torch

    single = pilco.controller
    batch = single.batched(restarts, torch.Generator().manual_seed(1))
    singles = []
    for r in range(restarts):
        c = copy.deepcopy(single)
        c.load_state_dict(batch.select(r))
        singles.append(c)

    def sequential() -> float:
        t0 = time.perf_counter()
        for c in singles:
            pilco.controller = c
            c.zero_grad()
            pilco.expected_cost().mean().backward()
        return time.perf_counter() - t0

    def batched() -> float:
        pilco.controller = batch
        batch.zero_grad()
        t0 = time.perf_counter()
        pilco.expected_cost().sum().backward()
        return time.perf_counter() - t0

    sequential(), batched()  # warm-up
    seq = sorted(sequential() for _ in range(repeats))[repeats // 2]
    bat = sorted(batched() for _ in range(repeats))[repeats // 2]
    pilco.controller = single
    return seq, bat


def time_search(pilco, restarts: int, maxiter: int, batched: bool) -> dict[str, float]:
    start_state = copy.deepcopy(pilco.controller.state_dict())
    t0 = time.perf_counter()
    result = pilco.optimize_policy(maxiter, restarts, seed=0, batched=batched)
    seconds = time.perf_counter() - t0
    pilco.controller.load_state_dict(start_state)
    return {
        "seconds": seconds,
        "evaluations": result.evaluations,
        "propagations": result.propagations,
        "best_cost": result.expected_cost,
        "restart_costs": result.restart_costs,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--restarts", type=int, nargs="+", default=[4])
    parser.add_argument("--maxiter", type=int, default=20)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "restarts.json"
    )
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    pilco = build(args.n, args.horizon)
    pilco.model.posterior_terms()
    # The first optimiser a process builds imports torch._dynamo (1-4 s here): pay it before
    # timing, or it lands on whichever mode runs first.
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
    rows = []
    print(
        f"policy restarts, n={args.n}, D=4, F=1, RBF 50, T={args.horizon}, float64, "
        f"{args.threads} threads"
    )
    print(f"{'R':>3} {'what':>8} {'sequential s':>13} {'batched s':>10} {'throughput gain':>16}")
    for R in args.restarts:
        seq, bat = time_evaluations(pilco, R, args.repeats)
        print(f"{R:>3} {'eval':>8} {seq:>13.3f} {bat:>10.3f} {seq / bat:>15.2f}x")
        s_seq = time_search(pilco, R, args.maxiter, batched=False)
        s_bat = time_search(pilco, R, args.maxiter, batched=True)
        # restart-evaluations per second (each restart's own evaluations, line search included)
        thr_seq = s_seq["evaluations"] / s_seq["seconds"]
        thr_bat = s_bat["evaluations"] / s_bat["seconds"]
        cost_gap = max(
            abs(a - b) / abs(a)
            for a, b in zip(s_seq["restart_costs"], s_bat["restart_costs"], strict=True)
        )
        print(
            f"{R:>3} {'search':>8} {s_seq['seconds']:>13.2f} {s_bat['seconds']:>10.2f} "
            f"{thr_bat / thr_seq:>15.2f}x   evaluations {s_seq['evaluations']} / "
            f"{s_bat['evaluations']}, best cost {s_seq['best_cost']:.4f} / "
            f"{s_bat['best_cost']:.4f}, restart costs differ by <= {cost_gap:.1e} relative"
        )
        rows.append(
            {
                "restarts": R,
                "eval_sequential_s": seq,
                "eval_batched_s": bat,
                "eval_throughput_gain": seq / bat,
                "search_sequential": s_seq,
                "search_batched": s_bat,
                "search_throughput_gain": thr_bat / thr_seq,
                "search_restart_cost_max_rel_gap": cost_gap,
            }
        )
    marginal = []
    for lo, hi in itertools.pairwise(rows):
        per_restart = (hi["eval_batched_s"] - lo["eval_batched_s"]) / (
            hi["restarts"] - lo["restarts"]
        )
        single = hi["eval_sequential_s"] / hi["restarts"]
        bound = single / per_restart if per_restart > 0 else float("inf")
        marginal.append(
            {
                "from": lo["restarts"],
                "to": hi["restarts"],
                "batched_s_per_added_restart": per_restart,
                "sequential_s_per_restart": single,
                "gain_bound": bound,
            }
        )
        print(
            f"R {lo['restarts']} -> {hi['restarts']}: the batch costs {per_restart:.4f} s per added "
            f"restart against {single:.4f} s for one sequential evaluation (no batch gains more "
            f"than {bound:.2f}x at that cost)"
        )
    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "threads": args.threads,
        "n": args.n,
        "horizon": args.horizon,
        "maxiter": args.maxiter,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows, "marginal": marginal}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
