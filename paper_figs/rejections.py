"""Safe-PILCO's candidate risks, rejected candidates and penalty λ over the iterations.

    python paper_figs/rejections.py RUN_DIR... [--out DIR]

See :func:`safe_pilco.figures.figure_script` for the options (``--help``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safe_pilco.figures import figure_script


def main(argv: Sequence[str] | None = None) -> int:
    return figure_script("rejections", argv)


if __name__ == "__main__":
    sys.exit(main())
