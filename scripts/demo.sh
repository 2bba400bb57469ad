#!/usr/bin/env bash
# The main job on the bundled example: `facemorph fit configs/demo.yaml`. The builtin face-like shell
# (tricubic Hermite host, groups skin/deep) with two embedded muscles is fitted, with volume preservation,
# to a synthetic upright-gravity (sag) scan of it, and the muscles are carried along by host-mesh transfer.
# The run directory is runs/demo/: resolved config, log, metrics.jsonl, checkpoint, customized host and
# muscles (EX, VTU/VTP), metrics.json (the paper's Table 1 layout) and figures/. Arguments go to
# `facemorph fit` (key=value overrides, --resume, -q).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
.venv/bin/python -m facemorph fit configs/demo.yaml "$@"
