"""x–y trajectories over the obstacles / unsafe regions with the predicted 2σ ellipses.

    python paper_figs/trajectories.py RUN_DIR... [--out DIR] [--episode N]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.trajectories` of the first seed of each group of the runs given
(``--episode``: the learned episode whose planned trajectory is drawn, default the last) into
``--out/FAMILY_trajectories.FORMAT``, FAMILY the runs' configuration names. The command line, the saving and the exit status (1 when the runs lack the
figure's data) are those of every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, trajectories
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure of each group's first run, planned trajectory of learned episode
    ``--episode``."""
    return trajectories(runs, episode=args.episode)


main = figure_script("trajectories", draw, episode=True)

if __name__ == "__main__":
    sys.exit(main())
