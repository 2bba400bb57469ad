#!/usr/bin/env bash
# The main job: `facemorph fit configs/real_scan.yaml`. The fsaverage face model (MNE's MRI-derived average
# head: a tricubic Hermite superficial-fascia host with seven embedded muscles, built by facemorph.template)
# is registered on the shared landmarks to menpo3d's real face scan james.obj (another person; both fetched
# from PyPI into ~/.cache/facemorph on the first run), then fitted with volume preservation and its landmarks
# pulled to the scan's, and the muscles are carried along by host-mesh transfer. It prints the paper's
# Table 1 rows and the landmark errors; the run directory runs/real_scan/ holds the resolved config, log,
# metrics.jsonl, checkpoint, the customized host and muscles (EX, VTU/VTP; subject/ in the scan's frame), the
# registered scan, metrics.json/md and figures/. Arguments go to `facemorph fit` (key=value overrides,
# --resume, -q). The synthetic quick look is `facemorph fit configs/demo.yaml`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/python -m facemorph fit configs/real_scan.yaml "$@"
