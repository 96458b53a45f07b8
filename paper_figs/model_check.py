"""GP one-step predictions (± 2σ) of the held-out last episode against the realised increments.

    python paper_figs/model_check.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.model_check` of the first seed of each group of the runs given
(run directories, or folders of them) into ``--out/FAMILY_model_check.FORMAT``, FAMILY the runs'
configuration names. The command line,
the saving and the exit status (1 when the runs lack the figure's data) are those of every figure
script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, model_check
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure of each group's first run."""
    return model_check(runs)


main = figure_script("model_check", draw)

if __name__ == "__main__":
    sys.exit(main())
