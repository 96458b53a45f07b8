"""Long-term prediction (means ± 2σ) of a learned episode against the realised trajectory.

    python paper_figs/prediction.py RUN_DIR... [--out DIR] [--episode N]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.long_term_prediction` of the first seed of each group of the runs
given (``--episode``: a learned-episode number, default the last learned one) into
``--out/FAMILY_prediction.FORMAT``, FAMILY the runs' configuration names.
The command line, the saving and the exit status (1 when the runs lack the figure's data) are those
of every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, long_term_prediction
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure of each group's first run, learned episode ``--episode``."""
    return long_term_prediction(runs, args.episode)


main = figure_script("prediction", draw, episode=True)

if __name__ == "__main__":
    sys.exit(main())
