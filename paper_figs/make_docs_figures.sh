#!/usr/bin/env bash
# Regenerate the figures of the documentation in docs/figures/: one PNG per figure kind, drawn by
# `safe-pilco figures` from the README's comparison sweep (Safe-PILCO against plain PILCO on the
# crossing cars, seeds 0 and 1):
#   bash paper_figs/make_docs_figures.sh [SWEEP_FOLDER]   (default runs/docs-sweep; OUT=DIR to write elsewhere)
# The sweep is resumable: an existing finished folder is reused, an interrupted one continued.
# About 4 minutes on 2 cores (4 runs, one torch thread each).
set -euo pipefail
cd "$(dirname "$0")/.."
SWEEP=${1:-runs/docs-sweep}
OUT=${OUT:-docs/figures}
CLI=${SAFE_PILCO:-safe-pilco}
export OMP_NUM_THREADS=1
run() { echo "+ $*"; "$@"; }
run "$CLI" sweep linear-cars --seeds 0-1 --grid safety.enabled=true,false \
  --workers 1 --threads 1 --out "$SWEEP"
run "$CLI" figures "$SWEEP" --out "$OUT" --format png --dpi 120
