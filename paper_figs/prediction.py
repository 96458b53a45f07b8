"""Long-term prediction (means ± 2σ) of a learned episode against the realised trajectory.

    python paper_figs/prediction.py RUN_DIR... [--out DIR] [--episode N]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.long_term_prediction` of the first run given (``--episode``:
default the last learned one) into ``--out/NAME_prediction.FORMAT``, NAME that run's configuration.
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
    """The figure of the first run given, episode ``--episode``."""
    return long_term_prediction(runs[0], args.episode)


main = figure_script("prediction", draw, episode=True)

if __name__ == "__main__":
    sys.exit(main())
