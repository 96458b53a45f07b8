"""x–y trajectories over the obstacles / unsafe regions with the predicted 2σ ellipses.

    python paper_figs/trajectories.py RUN_DIR... [--out DIR]

See :func:`safe_pilco.figures.figure_script` for the options (``--help``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safe_pilco.figures import figure_script


def main(argv: Sequence[str] | None = None) -> int:
    return figure_script("trajectories", argv)


if __name__ == "__main__":
    sys.exit(main())
