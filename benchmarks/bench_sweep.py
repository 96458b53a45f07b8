"""Wall time of one small linear-cars sweep on each backend and worker count.

    python benchmarks/bench_sweep.py [--seeds 0-2] [--grid safety.threshold=0.05,0.1]
        [--cases local:1 local:2 ray:2] [--keep DIR]

Each case runs the same sweep (every member with one torch thread) into a fresh folder and
times :func:`safe_pilco.sweep.run_sweep` end to end (pool or Ray start-up included). The table
gives the speed-up over ``local:1`` (else the first case), the CPU time of the local pool's
workers over the wall time (the cores they really got) and whether every member's final return
equals the first case's (the members are deterministic, so they must). The 1-minute load
average before and after each case is recorded: on a shared machine other people's processes
take cores too, which lowers the measured speed-up. Results: ``benchmarks/results/sweep.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

from safe_pilco.sweep import cores, parse_grid, parse_seeds, read_index, run_sweep

SETTINGS = [
    "random_rollouts=2",
    "iterations=2",
    "controller.num_basis=10",
    "policy.maxiter=10",
    "policy.initial_restarts=1",
    "model.maxiter=30",
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default="linear-cars")
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--grid", action="append", default=None)
    parser.add_argument("--cases", nargs="+", default=["local:1", "local:2", "ray:2"])
    parser.add_argument("--keep", help="keep the sweep folders under this folder")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "sweep.json"))
    args = parser.parse_args(argv)
    grid = parse_grid(args.grid or ["safety.threshold=0.05,0.1"])
    seeds = parse_seeds(args.seeds)
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    results = []
    reference: dict[str, str] | None = None
    for case in args.cases:
        backend, workers = case.split(":")
        folder = base / case.replace(":", "-")
        shutil.rmtree(folder, ignore_errors=True)
        load_before = os.getloadavg()[0]
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu0 = usage.ru_utime + usage.ru_stime
        t0 = time.perf_counter()
        result = run_sweep(
            args.experiment,
            folder,
            seeds=seeds,
            grid=grid,
            overrides=SETTINGS,
            workers=int(workers),
            threads=1,
            backend=backend,
            say=lambda _m: None,
        )
        seconds = time.perf_counter() - t0
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        # CPU time of the pool's worker processes (Ray's workers are not our children)
        cpu = usage.ru_utime + usage.ru_stime - cpu0 if backend == "local" else None
        returns = {r["member"]: r["final_return"] for r in read_index(folder)}
        reference = reference or returns
        member_seconds = [float(r["wall_seconds"]) for r in read_index(folder)]
        results.append(
            {
                "case": case,
                "backend": backend,
                "workers": int(workers),
                "threads": 1,
                "members": len(result.rows),
                "done": result.count("done"),
                "seconds": round(seconds, 2),
                "member_seconds_sum": round(sum(member_seconds), 2),
                "worker_cpu_seconds": None if cpu is None else round(cpu, 2),
                "identical_returns": returns == reference,
                "load_before": round(load_before, 2),
                "load_after": round(os.getloadavg()[0], 2),
            }
        )
        print(f"{case}: {seconds:.1f} s", file=sys.stderr, flush=True)
    # speed-up over one local worker when that case ran, else over the first case
    base_case = next((r for r in results if r["case"] == "local:1"), results[0])
    first = base_case["seconds"]
    print(
        f"{results[0]['members']} members ({args.experiment}, "
        f"{' '.join(SETTINGS)}), {cores()} cores"
    )
    print(
        "| case | wall s | sum of member s | worker CPU s (cores busy) | "
        f"speed-up vs {base_case['case']} | same returns | load 1-min |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in results:
        r["speedup"] = round(first / r["seconds"], 3)
        cpu = r["worker_cpu_seconds"]
        busy = "-" if cpu is None else f"{cpu:.1f} ({cpu / r['seconds']:.2f})"
        print(
            f"| {r['case']} | {r['seconds']:.1f} | {r['member_seconds_sum']:.1f} | {busy} | "
            f"{r['speedup']:.2f}× | {'yes' if r['identical_returns'] else 'NO'} | "
            f"{r['load_before']} → {r['load_after']} |"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "experiment": args.experiment,
        "settings": SETTINGS,
        "grid": grid,
        "seeds": seeds,
        "cores": cores(),
        "machine": platform.processor() or platform.machine(),
        "fused_kernel": os.environ.get("SAFE_PILCO_NO_FUSED", "") != "1",
    }
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")
    print(f"saved {out}")
    if not args.keep:
        shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
