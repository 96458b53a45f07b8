"""Safe-PILCO against plain PILCO over seeds: violations, return, and ε or λ.

    python paper_figs/safety_performance.py RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.safety_performance` of the runs given (run directories, or
folders of them: e.g. the folder of ``safe-pilco sweep linear-cars --grid
safety.enabled=true,false``), grouped by what differs between them, into
``--out/FAMILY_safety_performance.FORMAT``. At least one group must run Safe-PILCO and one plain
PILCO. The command line, the saving and the exit status (1 when the runs lack the figure's data)
are those of every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, safety_performance
from safe_pilco.plotting.script import figure_script


def draw(runs: list[Path], args: argparse.Namespace) -> FigureResult:
    """The figure of every group of the runs given (Safe-PILCO's and PILCO's)."""
    return safety_performance(runs)


main = figure_script("safety_performance", draw)

if __name__ == "__main__":
    sys.exit(main())
