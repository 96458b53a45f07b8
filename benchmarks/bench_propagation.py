"""Wall time and peak memory of one ``expected_cost()`` + backward (PILCO's policy objective).

Configuration (issue 2): state dim 4, action dim 1, RBF controller with 50 basis functions,
T = 40, float64, 2 threads, n training transitions of a smooth synthetic dynamics model.
Each (n, kernel) runs in a fresh subprocess so that its peak resident memory (``ru_maxrss``) is
its own. ``torch`` is the pure-torch moment-matching path, ``fused`` the C++ kernel
(``safe_pilco/moments/_fused.cpp``, built on first use); the TF/GPflow reference times are the
ones measured on this kind of machine (issue 2).

    python benchmarks/bench_propagation.py [--sizes 100 300 1000] [--paths torch fused]
        [--repeats 5] [--threads 2] [--out FILE]

Prints a table and writes JSON (default ``benchmarks/results/propagation.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

#: Measured on this kind of machine for the public TensorFlow/GPflow implementation (issue 2).
REFERENCE_TF = {100: (0.28, 0.9), 300: (1.5, 2.1), 1000: (22.8, 14.3)}


def measure(n: int, repeats: int, threads: int, horizon: int, path: str) -> dict[str, float]:
    import torch

    import safe_pilco.moments.se as se
    from safe_pilco import MGPR, PILCO, RBFController, SaturatingCost
    from safe_pilco.moments.fused import fused_available

    torch.set_num_threads(threads)
    se.USE_FUSED = path == "fused"
    if path == "fused" and not fused_available():
        raise SystemExit("the fused kernel is not available on this machine")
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
    pilco = PILCO(
        model, controller, cost, horizon, torch.zeros(D), 0.01 * torch.eye(D, dtype=torch.float64)
    )
    model.posterior_terms()  # the factorisation is cached across objective evaluations

    def once() -> float:
        controller.zero_grad()
        t0 = time.perf_counter()
        value = pilco.expected_cost()
        value.backward()
        return time.perf_counter() - t0

    once()  # warm-up
    times = sorted(once() for _ in range(repeats))
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {
        "n": n,
        "path": path,
        "median_s": times[len(times) // 2],
        "min_s": times[0],
        "peak_rss_gib": peak_gib,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "propagation.json"
    )
    parser.add_argument(
        "--paths",
        nargs="+",
        default=["torch", "fused"],
        choices=["torch", "fused"],
        help="moment-matching kernels to time (default: both)",
    )
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--path", default="torch", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        row = measure(args.worker, args.repeats, args.threads, args.horizon, args.path)
        print(json.dumps(row))
        return
    rows = []
    for n in args.sizes:
        for path in args.paths:
            cmd = [sys.executable, __file__, "--worker", str(n), "--path", path]
            cmd += ["--repeats", str(args.repeats), "--threads", str(args.threads)]
            cmd += ["--horizon", str(args.horizon)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    import torch

    print(
        f"expected_cost() + backward, D=4, F=1, RBF 50, T={args.horizon}, float64, "
        f"{args.threads} threads"
    )
    print(
        f"{'n':>6} {'kernel':>7} {'median s':>9} {'min s':>7} {'peak GiB':>9} {'TF s':>6} "
        f"{'speed-up':>9}"
    )
    for row in rows:
        ref = REFERENCE_TF.get(row["n"])
        ratio = f"{ref[0] / row['median_s']:.1f}x" if ref else "-"
        ref_s = f"{ref[0]:.2f}" if ref else "-"
        print(
            f"{row['n']:>6} {row['path']:>7} {row['median_s']:>9.3f} {row['min_s']:>7.3f} "
            f"{row['peak_rss_gib']:>9.2f} {ref_s:>6} {ratio:>9}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "threads": args.threads,
        "horizon": args.horizon,
        "repeats": args.repeats,
        "reference_tf_s_gib": {str(k): v for k, v in REFERENCE_TF.items()},
    }
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
