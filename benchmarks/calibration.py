"""Calibration of Safe-PILCO's predicted violation probabilities on a learned model.

    python benchmarks/calibration.py RUN_DIR [RUN_DIR ...] [--samples 10000] [--out FILE]

For each run directory (a finished or interrupted run with constraints), the last learned model
and controller are restored; the per-step violation probabilities predicted by moment matching
are compared with the frequencies in ``--samples`` trajectories drawn from the same model
(:mod:`safe_pilco.safety.calibration`). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from safe_pilco.experiment.loop import load_run
from safe_pilco.safety.calibration import violation_calibration


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "calibration.json"
    )
    args = parser.parse_args()
    torch.set_num_threads(2)
    rows = []
    print(
        f"{'run':40s} {'max |gap|':>10} {'mean |gap|':>11} {'max pred':>9} {'max obs':>8} {'MC se@max':>10}"
    )
    for run_dir in args.runs:
        loop = load_run(run_dir)
        if not loop.constraints:
            raise SystemExit(f"{run_dir}: the run has no constraints to calibrate")
        result = violation_calibration(
            loop.pilco(), loop.constraints, args.samples, to_raw=loop.normalizer
        )
        worst = int(result.predicted.argmax())
        se = float(result.standard_error.flatten()[worst])
        rows.append(
            {
                "run": str(run_dir),
                "samples": args.samples,
                "max_gap": result.max_gap,
                "mean_gap": result.mean_gap,
                "max_predicted": float(result.predicted.max()),
                "max_observed": float(result.observed.max()),
                "predicted": result.predicted.tolist(),
                "observed": result.observed.tolist(),
            }
        )
        print(
            f"{run_dir!s:40s} {result.max_gap:>10.4f} {result.mean_gap:>11.4f} "
            f"{float(result.predicted.max()):>9.4f} {float(result.observed.max()):>8.4f} {se:>10.4f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
