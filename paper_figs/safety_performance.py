"""Safe-PILCO against plain PILCO over seeds: violations, return, and ε or λ.

    python paper_figs/safety_performance.py --safe RUN_DIR... --unsafe RUN_DIR... [--out DIR]

See :func:`safe_pilco.figures.figure_script` for the options (``--help``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safe_pilco.figures import figure_script


def main(argv: Sequence[str] | None = None) -> int:
    return figure_script("safety_performance", argv)


if __name__ == "__main__":
    sys.exit(main())
