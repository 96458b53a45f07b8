"""GP one-step predictions (± 2σ) of the held-out last episode against the realised increments.

    python paper_figs/model_check.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.model_check` of the first run given: run directories, or folders
of run directories. Writes ``--out/STEM.FORMAT`` (default stem ``NAME_model_check``, NAME the first
run's configuration name). Exit status 1, saying which file or key is missing, when the runs lack
the figure's data.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safe_pilco.cli import add_figure_output_arguments, figure_script_parser
from safe_pilco.plotting import FigureDataError, Run, find_runs, model_check, save_figure

NAME = "model_check"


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
        result = model_check(runs[0])
        stem = args.stem or f"{Run(runs[0]).name}_{NAME}"
    except FigureDataError as exc:
        print(f"{NAME}.py: {exc}", file=sys.stderr)
        return 1
    for path in save_figure(result.figure, args.out, stem, formats=args.formats, dpi=args.dpi):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
