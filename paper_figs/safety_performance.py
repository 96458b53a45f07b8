"""Safe-PILCO against plain PILCO over seeds: violations, return, and ε or λ.

    python paper_figs/safety_performance.py --safe RUN_DIR... --unsafe RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.safety_performance` of the Safe-PILCO runs (``--safe``) against
the PILCO runs (``--unsafe``): run directories, or folders of run directories. Writes
``--out/STEM.FORMAT`` (default stem ``SAFE_vs_UNSAFE_safety_performance``, from the first runs'
configuration names). Exit status 1, saying what is missing, when the runs lack the figure's data.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safe_pilco.cli import add_figure_output_arguments, figure_script_parser
from safe_pilco.plotting import FigureDataError, Run, find_runs, safety_performance, save_figure

NAME = "safety_performance"


def main(argv: Sequence[str] | None = None) -> int:
    """Make the figure from the command line ``argv``; returns the exit status."""
    parser = figure_script_parser(NAME)
    parser.add_argument("--safe", nargs="+", required=True, help="Safe-PILCO run directories")
    parser.add_argument("--unsafe", nargs="+", required=True, help="PILCO run directories")
    add_figure_output_arguments(parser, NAME)
    args = parser.parse_args(argv)
    try:
        safe, unsafe = find_runs(args.safe), find_runs(args.unsafe)
        if not safe or not unsafe:
            raise FigureDataError(f"no run directory in {args.safe if not safe else args.unsafe}")
        result = safety_performance(safe, unsafe)
        stem = args.stem or f"{Run(safe[0]).name}_vs_{Run(unsafe[0]).name}_{NAME}"
    except FigureDataError as exc:
        print(f"{NAME}.py: {exc}", file=sys.stderr)
        return 1
    for path in save_figure(result.figure, args.out, stem, formats=args.formats, dpi=args.dpi):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
