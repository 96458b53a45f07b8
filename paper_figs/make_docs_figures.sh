#!/usr/bin/env bash
# Regenerate the README figures in docs/figures/ (PNG, 120 dpi) from finished runs.
#   bash paper_figs/make_docs_figures.sh [RUNS_FOLDER]     (default /tmp/exp; OUT=DIR to write elsewhere)
# RUNS_FOLDER holds run directories named NAME-seedN (safe-pilco run NAME --seed N --out ...).
# Figures whose runs are absent are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-/tmp/exp}
OUT=${OUT:-docs/figures}
OPTS=(--out "$OUT" --format png --dpi 120)
PY=${PYTHON:-python}
finished() {  # the given run directories whose metrics.csv has every configured episode
  for d in "$@"; do
    [ -f "$d/metrics.csv" ] || continue
    "$PY" - "$d" <<'PYEOF' && echo "$d"
import sys, tomllib
from pathlib import Path
d = Path(sys.argv[1]); c = tomllib.loads((d / "config.toml").read_text())
rows = (d / "metrics.csv").read_text().splitlines()[1:]
sys.exit(0 if len(rows) >= c.get("random_rollouts", 1) + c.get("iterations", 5) else 1)
PYEOF
  done
}
run() { echo "+ $*"; "$@"; }
mapfile -t MC < <(finished "$RUNS"/mountain-car-seed*)
mapfile -t PEND < <(finished "$RUNS"/pendulum-seed*)
mapfile -t CP < <(finished "$RUNS"/cartpole-seed*)
mapfile -t LC < <(finished "$RUNS"/linear-cars-seed*)
mapfile -t LCU < <(finished "$RUNS"/linear-cars-unsafe-seed*)
mapfile -t OB < <(finished "$RUNS"/obstacle-seed*)
[ ${#MC[@]} -gt 0 ] && run "$PY" paper_figs/learning_curves.py "${MC[@]}" "${OPTS[@]}"
[ ${#PEND[@]} -gt 0 ] && run "$PY" paper_figs/learning_curves.py "${PEND[@]}" "${OPTS[@]}"
[ ${#PEND[@]} -gt 0 ] && run "$PY" paper_figs/model_check.py "${PEND[0]}" "${OPTS[@]}"
[ ${#CP[@]} -gt 0 ] && run "$PY" paper_figs/learning_curves.py "${CP[@]}" "${OPTS[@]}"
[ ${#CP[@]} -gt 0 ] && run "$PY" paper_figs/prediction.py "${CP[0]}" "${OPTS[@]}"
# Safe-PILCO vs PILCO on the seeds finished in both (same seeds: same random rollouts)
SAFE=(); UNSAFE=()
for d in "${LC[@]}"; do
  u="$RUNS/linear-cars-unsafe-${d##*-}"
  for v in "${LCU[@]}"; do [ "$v" = "$u" ] && SAFE+=("$d") && UNSAFE+=("$u"); done
done
if [ ${#SAFE[@]} -gt 0 ]; then
  run "$PY" paper_figs/safety_performance.py --safe "${SAFE[@]}" --unsafe "${UNSAFE[@]}" "${OPTS[@]}"
fi
[ ${#LC[@]} -gt 0 ] && run "$PY" paper_figs/trajectories.py "${LC[0]}" "${OPTS[@]}"
[ ${#LC[@]} -gt 0 ] && run "$PY" paper_figs/calibration.py "${LC[@]}" "${OPTS[@]}"
if [ ${#OB[@]} -gt 0 ]; then
  run "$PY" paper_figs/trajectories.py "${OB[0]}" "${OPTS[@]}"
  run "$PY" paper_figs/learning_curves.py "${OB[@]}" "${OPTS[@]}"
  run "$PY" paper_figs/rejections.py "${OB[@]}" "${OPTS[@]}"
fi
exit 0
