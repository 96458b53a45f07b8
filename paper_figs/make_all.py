"""Regenerate every figure for the runs in a folder.

    python paper_figs/make_all.py RUNS_FOLDER [RUNS_FOLDER ...] --out DIR [--only NAME ...]
        [--format png pdf] [--dpi 150] [--episode N]

Run directories (those with a ``config.toml``) are grouped by their configuration name; figures
whose inputs are absent are skipped, saying which file is missing.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from safe_pilco.cli import add_figure_arguments, run_figures_command


def main(argv: Sequence[str] | None = None) -> int:
    """Make the figures from the command line ``argv``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="make_all.py", description="Make every figure for the runs in a folder."
    )
    add_figure_arguments(parser, metavar="RUNS_FOLDER")
    return run_figures_command(parser.parse_args(argv), prog="make_all.py")


if __name__ == "__main__":
    sys.exit(main())
