"""The policy objective + gradient on a busy machine: threads, competing processes (issue 26).

    python benchmarks/bench_threads.py [--sizes 100 300 1000 cdp] [--competitors 0 1 2]
        [--threads 1 2 default] [--backends adaptive openmp openmp-passive] [--repeats 7]
        [--rounds 1] [--budget 20] [--wait-quiet 0.5] [--out FILE]

Times one ``expected_cost()`` + backward (bench_propagation.py's problem: D = 4, RBF 50, T = 40,
float64, exact GP of ``n`` transitions; ``cdp`` is the cart-double-pendulum's late size: D = 6
with its two angles as features, RBF 200, T = 100, FITC with M = 400 inducing inputs of
n = 1500 transitions, the configuration's ``max_data``) while 0, 1 or 2 other CPU-bound processes
(``python -c "while True: pass"``, started and stopped here, each ending itself after
``--budget`` × the configurations it overlaps, whatever happens to this script) compete for the
cores. Each configuration runs in a fresh process.

``--threads``: torch threads; ``default`` sets none (torch's default: the cores it may use).
``--backends``: how the fused kernel's parallel regions run: ``adaptive`` (the default since
issue 26: the region's ``torch.get_num_threads()`` virtual threads claimed by a team of torch's
OpenMP threads sized to the cores the other processes leave free, down to the calling thread
alone), ``claim`` (the same with the team fixed at the thread count: only the claiming),
``openmp`` (libgomp's team, as torch's own operations: the behaviour before) or
``openmp-passive`` (that with ``OMP_WAIT_POLICY=PASSIVE`` set before torch starts: no spinning,
but every region still waits for all its threads), side by side in one run; one thread runs
serially with any (timed once, as ``-``); ``default`` threads are timed with the first backend
only (the library's default is ``adaptive``).

A row's ``median_s`` is the median over its evaluations (over rounds: the median of the rounds'
medians); ``cpu_s`` is the process's CPU time per evaluation (spinning threads show there);
``vs_1t`` is the median over the 1-thread median under the same competition. The 1-minute load
average is recorded before each block of configurations (``--wait-quiet L`` first waits, up to
five minutes, for it to drop below ``L``). Prints a table and writes JSON (default
``benchmarks/results/bench_threads.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: The sizes: name -> bench_propagation.build_pilco's keyword arguments.
SIZES: dict[str, dict[str, Any]] = {
    "100": {"n": 100, "horizon": 40},
    "300": {"n": 300, "horizon": 40},
    "1000": {"n": 1000, "horizon": 40},
    # experiments/cart-double-pendulum.toml late in a run: max_data 1500 (> sparse_above 1000,
    # so FITC with inducing = 400), num_basis 200, horizon 100, angle_dims [4, 5]
    "cdp": {
        "n": 1500,
        "horizon": 100,
        "model_kind": "sparse-400",
        "features": "angles2",
        "state_dim": 6,
        "basis": 200,
    },
}

#: Who runs the kernel's parallel regions (see the docstring).
BACKENDS = ("adaptive", "claim", "openmp", "openmp-passive")

#: A competing CPU-bound process that ends itself after argv[1] seconds.
BUSY = "import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end: pass"


def load_1min() -> float:
    """The 1-minute load average (``nan`` where the OS does not tell)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def wait_quiet(threshold: float, limit_s: float = 300.0) -> float:
    """Wait (up to ``limit_s``) until the 1-minute load is below ``threshold``; returns it."""
    deadline = time.monotonic() + limit_s
    while load_1min() >= threshold and time.monotonic() < deadline:
        time.sleep(5.0)
    return load_1min()


def start_competitors(count: int, lifetime_s: float) -> list[subprocess.Popen[bytes]]:
    """``count`` busy processes, each ending itself after ``lifetime_s`` at the latest."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", BUSY, str(lifetime_s)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(count)
    ]
    time.sleep(0.5)  # let them get going
    return procs


def stop_competitors(procs: list[subprocess.Popen[bytes]]) -> None:
    for proc in procs:
        proc.kill()
    for proc in procs:
        proc.wait()


def measure(size: str, threads: str, backend: str, repeats: int, budget_s: float) -> dict[str, Any]:
    """One configuration, in this process: evaluations of the objective + gradient until
    ``repeats`` are done or ``budget_s`` is spent (at least three), after one warm-up."""
    import torch
    from bench_propagation import build_pilco

    from safe_pilco.moments import fused

    if threads != "default":
        torch.set_num_threads(int(threads))
    if not fused.fused_available():
        raise SystemExit(f"the fused kernel is not available: {fused.unavailable_reason()}")
    fused.set_parallel_backend("openmp" if backend.startswith("openmp") else "adaptive")
    fused.set_team_threads(torch.get_num_threads() if backend == "claim" else None)
    pilco = build_pilco(**SIZES[size])
    pilco.model.posterior_terms()  # the factorisation is cached across evaluations

    def once() -> tuple[float, float]:
        pilco.controller.zero_grad()
        t0, c0 = time.perf_counter(), time.process_time()
        pilco.expected_cost().backward()
        return time.perf_counter() - t0, time.process_time() - c0

    once()
    stats0 = fused.team_stats()
    walls, cpus = [], []
    start = time.perf_counter()
    while len(walls) < repeats and (len(walls) < 3 or time.perf_counter() - start < budget_s):
        wall, cpu = once()
        walls.append(wall)
        cpus.append(cpu)
    stats1 = fused.team_stats()
    walls.sort()
    team = int(stats1["team_regions"]) - int(stats0["team_regions"])  # type: ignore[arg-type]
    alone = int(stats1["serial_regions"]) - int(stats0["serial_regions"])  # type: ignore[arg-type]
    return {
        "size": size,
        "threads": threads,
        "threads_used": torch.get_num_threads(),
        "backend": backend,
        "median_s": walls[len(walls) // 2],
        "min_s": walls[0],
        "max_s": walls[-1],
        "cpu_s": sorted(cpus)[len(cpus) // 2],
        "evaluations": len(walls),
        # regions of 2+ threads run by a team / by the calling thread alone (adaptive, claim)
        "team_regions": team,
        "alone_regions": alone,
    }


def _worker(args: argparse.Namespace) -> None:
    print(json.dumps(measure(args.size, args.thread, args.backend, args.repeats, args.budget)))


def _configs(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """(size, threads, backend): one thread is serial on either backend, so it runs once."""
    out = []
    for size in args.sizes:
        for threads in args.threads:
            backends = {"1": ["-"], "default": args.backends[:1]}.get(threads, args.backends)
            for backend in backends:
                out.append((size, threads, backend))
    return out


def run_config(size: str, threads: str, backend: str, args: argparse.Namespace) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--worker", "--size", size, "--thread", threads]
    cmd += ["--backend", "adaptive" if backend == "-" else backend]
    cmd += ["--repeats", str(args.repeats), "--budget", str(args.budget)]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    if backend == "openmp-passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"  # read by libgomp when torch loads it
    # the worker's own limit: its evaluations stop after the budget; setup and warm-up (a slow
    # evaluation under contention) get generous room, then it is killed
    out = subprocess.run(
        cmd, check=True, capture_output=True, text=True, env=env, timeout=120 + 4 * args.budget
    )
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row["backend"] = backend
    return row


def merge_rounds(found: list[dict[str, Any]]) -> dict[str, Any]:
    medians = sorted(r["median_s"] for r in found)
    row = dict(found[0])
    row["median_s"] = medians[len(medians) // 2]
    row["min_s"] = min(r["min_s"] for r in found)
    row["max_s"] = max(r["max_s"] for r in found)
    row["cpu_s"] = sorted(r["cpu_s"] for r in found)[len(found) // 2]
    row["round_medians_s"] = [r["median_s"] for r in found]
    row["loads"] = [r["load"] for r in found]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--competitors", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--threads", nargs="+", default=["1", "2", "default"])
    parser.add_argument("--backends", nargs="+", default=["adaptive", "openmp", "openmp-passive"])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument(
        "--budget", type=float, default=20.0, help="seconds of evaluations per configuration"
    )
    parser.add_argument("--wait-quiet", type=float, help="wait for the 1-minute load < this")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "bench_threads.json"
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--size", help=argparse.SUPPRESS)
    parser.add_argument("--thread", help=argparse.SUPPRESS)
    parser.add_argument("--backend", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args)
        return
    for t in args.threads:
        if t != "default" and not (t.isdigit() and int(t) >= 1):
            parser.error(f"--threads: expected positive integers or 'default', got {t!r}")
    for b in args.backends:
        if b not in BACKENDS:
            parser.error(f"--backends: expected some of {BACKENDS}, got {b!r}")
    if any(c < 0 for c in args.competitors) or args.rounds < 1 or args.repeats < 3:
        parser.error("--competitors >= 0, --rounds >= 1 and --repeats >= 3 expected")
    configs = _configs(args)
    runs: dict[tuple[int, str, str, str], list[dict[str, Any]]] = {}
    for _ in range(args.rounds):
        for count in args.competitors:
            load = wait_quiet(args.wait_quiet) if args.wait_quiet else load_1min()
            # each competitor ends itself after the block's longest possible duration
            lifetime = len(configs) * (130 + 4 * args.budget)
            procs = start_competitors(count, lifetime)
            try:
                for size, threads, backend in configs:
                    row = run_config(size, threads, backend, args)
                    row["competitors"], row["load"] = count, load
                    runs.setdefault((count, size, threads, backend), []).append(row)
                    print(
                        f"  competitors={count} size={size} threads={threads} "
                        f"backend={backend}: {row['median_s']:.3f} s",
                        file=sys.stderr,
                        flush=True,
                    )
            finally:
                stop_competitors(procs)
    rows = [merge_rounds(found) for found in runs.values()]
    serial = {(r["competitors"], r["size"]): r["median_s"] for r in rows if r["threads"] == "1"}
    for row in rows:
        base = serial.get((row["competitors"], row["size"]))
        row["vs_1t"] = row["median_s"] / base if base else None
    print_table(rows)
    import torch

    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "default_threads": torch.get_num_threads(),
        "repeats": args.repeats,
        "rounds": args.rounds,
        "budget_s": args.budget,
        "sizes": {name: SIZES[name] for name in args.sizes},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


def print_table(rows: list[dict[str, Any]]) -> None:
    print(
        "expected_cost() + backward: median s, min-max, CPU s per evaluation, x the 1-thread "
        "median, share of the kernel's regions run by the calling thread alone, 1-min load"
    )
    print(
        f"{'busy':>4} {'size':>5} {'threads':>8} {'backend':>14} {'median s':>9} "
        f"{'min-max s':>15} {'cpu s':>7} {'vs 1t':>6} {'alone':>6} {'load':>5}"
    )
    for row in sorted(rows, key=lambda r: (r["competitors"], list(SIZES).index(r["size"]))):
        threads = row["threads"]
        if threads == "default":
            threads = f"def({row['threads_used']})"
        ratio = f"{row['vs_1t']:.2f}" if row.get("vs_1t") else "-"
        spread = f"{row['min_s']:.3f}-{row['max_s']:.3f}"
        regions = row.get("team_regions", 0) + row.get("alone_regions", 0)
        alone = f"{row.get('alone_regions', 0) / regions:.0%}" if regions else "-"
        print(
            f"{row['competitors']:>4} {row['size']:>5} {threads:>8} {row['backend']:>14} "
            f"{row['median_s']:>9.3f} {spread:>15} {row['cpu_s']:>7.3f} {ratio:>6} {alone:>6} "
            f"{min(row['loads']):>5.2f}"
        )


if __name__ == "__main__":
    main()
