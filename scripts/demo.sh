#!/usr/bin/env bash
# The main job on the bundled example: build a face-like shell (tricubic Hermite, groups skin/deep),
# scan it in a known volume-preserving "puffing cheek" configuration (synthetic, 0.2 mm noise), fit the
# shell's skin to the scan with volume preservation, and report and export the result in runs/example/.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
FM=(.venv/bin/python -m facemorph)
OUT=runs/example
mkdir -p "$OUT"
"${FM[@]}" example shell --shape 10 8 2 -o "$OUT/shell.exf"
"${FM[@]}" info "$OUT/shell.exf"
"${FM[@]}" synthetic cheek "$OUT/shell.exf" --points 5000 --noise 0.2 -o "$OUT/scan.npy"
"${FM[@]}" fit-surface "$OUT/shell.exf" "$OUT/scan.npy" --group skin -o "$OUT/fitted.exf" "$@"
"${FM[@]}" convert "$OUT/fitted.exf" "$OUT/fitted_skin.vtp" --group skin
"${FM[@]}" convert "$OUT/fitted.exf" "$OUT/fitted.vtu"
"${FM[@]}" info "$OUT/fitted.exf"
