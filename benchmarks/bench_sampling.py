"""Sampled verification against the policy search it verifies.

For the problem of ``bench_propagation.py`` (exact GP of n transitions, D = 4, RBF controller of
50 basis functions, T = 40), times drawing S whole trajectories from the GP posterior
(:func:`safe_pilco.safety.sampling.sample_trajectories`, pathwise conditioning with J random
features) and one policy search (``optimize_policy(maxiter=50)``, one restart), in one process.
Prints a table and writes JSON.

    python benchmarks/bench_sampling.py [--sizes 100 300] [--samples 1000] [--features 256]
        [--threads 1] [--out benchmarks/results/bench_sampling.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_propagation import build_pilco


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300])
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--features", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--maxiter", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/bench_sampling.json")
    args = parser.parse_args()
    import torch

    from safe_pilco.safety.sampling import sample_trajectories

    torch.set_num_threads(args.threads)
    rows = []
    print(f"{'n':>6} {'sampling S=' + str(args.samples):>18} {'policy search':>14} {'ratio':>7}")
    for n in args.sizes:
        pilco = build_pilco(n, args.horizon)
        t0 = time.perf_counter()
        sample_trajectories(
            pilco, args.samples, features=args.features, generator=torch.Generator().manual_seed(0)
        )
        sampling = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = pilco.optimize_policy(maxiter=args.maxiter, restarts=1, seed=0)
        search = time.perf_counter() - t0
        rows.append(
            {
                "n": n,
                "sampling_s": round(sampling, 3),
                "search_s": round(search, 3),
                "search_evaluations": result.evaluations,
            }
        )
        print(f"{n:>6} {sampling:>17.2f}s {search:>13.2f}s {sampling / search:>7.2f}")
    conditions = {
        "samples": args.samples,
        "features": args.features,
        "horizon": args.horizon,
        "maxiter": args.maxiter,
        "threads": args.threads,
        "load_average_1min_at_end": os.getloadavg()[0],
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"conditions": conditions, "rows": rows}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
