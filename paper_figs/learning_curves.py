"""Realised cost per episode (median, interquartile range over seeds) with the predicted cost.

    python paper_figs/learning_curves.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.learning_curves` over all the runs given: run directories, or
folders of run directories. Writes ``--out/STEM.FORMAT`` (default stem ``NAME_learning_curves``,
NAME the first run's configuration name). Exit status 1, saying which file or key is missing, when
the runs lack the figure's data.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safe_pilco.cli import add_figure_output_arguments, figure_script_parser
from safe_pilco.plotting import FigureDataError, Run, find_runs, learning_curves, save_figure

NAME = "learning_curves"


def main(argv: Sequence[str] | None = None) -> int:
    """Make the figure from the command line ``argv``; returns the exit status."""
    parser = figure_script_parser(NAME)
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    add_figure_output_arguments(parser, NAME)
    args = parser.parse_args(argv)
    try:
        runs = find_runs(args.run_dirs)
        if not runs:
            raise FigureDataError(f"no run directory (with config.toml) in {args.run_dirs}")
        result = learning_curves(runs)
        stem = args.stem or f"{Run(runs[0]).name}_{NAME}"
    except FigureDataError as exc:
        print(f"{NAME}.py: {exc}", file=sys.stderr)
        return 1
    for path in save_figure(result.figure, args.out, stem, formats=args.formats, dpi=args.dpi):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
