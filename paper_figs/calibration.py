"""Reliability diagram of the per-step predicted violation probabilities, per constraint.

    python paper_figs/calibration.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.risk_calibration` pooled over the seeds of each group of the runs
given (run directories, or folders of them) into ``--out/FAMILY_calibration.FORMAT``, FAMILY the
runs' configuration names. The
command line, the saving and the exit status (1 when the runs lack the figure's data) are those of
every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, risk_calibration
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure pooled over the seeds of each group of the runs given."""
    return risk_calibration(runs)


main = figure_script("calibration", draw)

if __name__ == "__main__":
    sys.exit(main())
