"""Comparison table of obstacle-avoidance runs: Safe-PILCO, PILCO + safety filter, GP-MPC.

Reads run directories (``metrics.csv`` and ``config.toml``), labels each by its configuration
(``mpc.enabled`` -> GP-MPC, ``filter.enabled`` -> PILCO + filter, ``safety.enabled`` ->
Safe-PILCO, else PILCO) and prints, per method, over the learned episodes of all its runs:
successes, episodes with a violation, violating steps, mean realised cost, interventions, the
median compute per real step (``rollout_seconds / steps``: controller + filter or MPC, GP
prediction included) and the mean policy-search time per episode.

    python benchmarks/compare_obstacle.py RUN_DIR... [--learned N] [--out FILE]

Writes JSON (default ``benchmarks/results/obstacle_comparison.json``).
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import numpy as np


def label(config: dict) -> str:
    if config.get("mpc", {}).get("enabled"):
        return "GP-MPC"
    if config.get("filter", {}).get("enabled"):
        return f"PILCO + filter (H = {config['filter'].get('horizon', 1)})"
    return "Safe-PILCO" if config.get("safety", {}).get("enabled") else "PILCO"


def summarise(run_dirs: list[Path], learned: int | None = None) -> list[dict]:
    from safe_pilco.experiment.run_directory import read_metrics

    groups: dict[str, list[tuple[int, list[dict]]]] = {}
    for d in run_dirs:
        config = tomllib.loads((d / "config.toml").read_text())
        rows = [r for r in read_metrics(d) if r["kind"] == "learned"][:learned]
        groups.setdefault(label(config), []).append((int(config["seed"]), rows))
    out = []
    for name, runs in groups.items():
        rows = [r for _, rs in runs for r in rs]
        per_step = [float(r["rollout_seconds"]) / int(r["steps"]) for r in rows]
        policy = [float(r["policy_seconds"]) for r in rows if r.get("policy_seconds")]
        out.append(
            {
                "method": name,
                "seeds": sorted(s for s, _ in runs),
                "learned_episodes": len(rows),
                "successes": sum(int(r["success"]) for r in rows),
                "seeds_with_success": sum(any(int(r["success"]) for r in rs) for _, rs in runs),
                "episodes_with_violation": sum(int(r["violations"]) > 0 for r in rows),
                "violating_steps": sum(int(r["violations"]) for r in rows),
                "mean_realised_cost": float(np.mean([float(r["realised_cost"]) for r in rows])),
                "interventions": sum(int(r["interventions"] or 0) for r in rows),
                "median_ms_per_step": 1e3 * float(np.median(per_step)),
                "mean_policy_seconds": float(np.mean(policy)) if policy else 0.0,
            }
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument(
        "--learned", type=int, help="use only the first N learned episodes of each run"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).parent / "results" / "obstacle_comparison.json",
    )
    args = parser.parse_args()
    table = summarise(args.runs, args.learned)
    print(
        "| method | seeds | successes / learned episodes | seeds reaching the goal | episodes "
        "with a violation | violating steps | mean realised cost | interventions | compute "
        "per step | policy search per episode |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for t in table:
        print(
            f"| {t['method']} | {','.join(map(str, t['seeds']))} | {t['successes']} / "
            f"{t['learned_episodes']} | {t['seeds_with_success']} / {len(t['seeds'])} | "
            f"{t['episodes_with_violation']} | {t['violating_steps']} | "
            f"{t['mean_realised_cost']:.2f} | {t['interventions']} | "
            f"{t['median_ms_per_step']:.1f} ms | {t['mean_policy_seconds']:.1f} s |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"runs": [str(r) for r in args.runs], "learned": args.learned, "table": table}
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
