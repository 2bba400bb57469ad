#!/usr/bin/env bash
# The main job, for now: build an example face-like shell mesh (tricubic Hermite) to
# runs/example/shell.exf and describe it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
FM=(.venv/bin/python -m facemorph)
mkdir -p runs/example
"${FM[@]}" example shell -o runs/example/shell.exf
"${FM[@]}" info runs/example/shell.exf
