"""Realised cost per episode (median, interquartile range over seeds) with the predicted cost.

    python paper_figs/learning_curves.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.learning_curves` over all the runs given (run directories, or
folders of them), one curve per group (a sweep's grid cell, or a setting), into
``--out/FAMILY_learning_curves.FORMAT``, FAMILY the runs' configuration names.
The command line, the saving and the exit status (1 when the runs lack the figure's data) are those
of every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, learning_curves
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure over every run given, grouped by what differs (a sweep's grid values)."""
    return learning_curves(runs)


main = figure_script("learning_curves", draw)

if __name__ == "__main__":
    sys.exit(main())
