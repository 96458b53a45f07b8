"""Safe-PILCO against plain PILCO over seeds: violations, return, and ε or λ.

    python paper_figs/safety_performance.py --safe RUN_DIR... --unsafe RUN_DIR... [--out DIR]
        [--stem NAME] [--format png pdf] [--dpi 150]

Draws :func:`safe_pilco.plotting.safety_performance` of the Safe-PILCO runs (``--safe``) against
the PILCO runs (``--unsafe``), run directories or folders of them, into
``--out/SAFE_vs_UNSAFE_safety_performance.FORMAT`` (the first runs' configuration names). The
command line, the saving and the exit status (1 when the runs lack the figure's data) are those of
every figure script: :func:`safe_pilco.plotting.script.figure_script`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safe_pilco.plotting import FigureResult, safety_performance
from safe_pilco.plotting.script import figure_script


def draw(runs: dict[str, list[Path]], args: argparse.Namespace) -> FigureResult:
    """The figure of every Safe-PILCO run given against every PILCO run given."""
    return safety_performance(runs["safe"], runs["unsafe"])


GROUPS = {"safe": "Safe-PILCO run directories", "unsafe": "PILCO run directories"}
main = figure_script("safety_performance", draw, groups=GROUPS)

if __name__ == "__main__":
    sys.exit(main())
