"""The ``safe-pilco`` command: parses arguments and calls the library, nothing more."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def _demo(args: argparse.Namespace) -> int:
    import torch

    from .demo import run_demo

    torch.set_num_threads(args.threads)
    episodes = run_demo(seed=args.seed, iterations=args.iterations, verbose=True)
    learned = [e for e in episodes if e.kind == "learned"]
    print(
        f"done: {len(episodes)} episodes; last learned episode realised cost "
        f"{learned[-1].realised_cost:.2f} vs {episodes[0].realised_cost:.2f} for the first random one"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="safe-pilco", description="PILCO and Safe-PILCO: data-efficient, safe model-based RL."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="fit a GP model and learn a controller on a toy system")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument("--iterations", type=int, default=3, help="learning iterations (default 3)")
    demo.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    demo.set_defaults(func=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
