"""Safe-PILCO's candidate risks, rejected candidates and penalty λ over the iterations.

    python paper_figs/rejections.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.rejections` over all the runs given, one colour per seed (run
directories, or folders of them) into ``--out/NAME_rejections.FORMAT``, NAME the first run's
configuration. The command line, the saving and the exit status (1 when the runs lack the figure's
data) are those of every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, rejections
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure over every run given, one colour per run (named by group and seed)."""
    return rejections(runs)


main = figure_script("rejections", draw)

if __name__ == "__main__":
    sys.exit(main())
