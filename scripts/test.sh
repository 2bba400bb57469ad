#!/usr/bin/env bash
# Set up the environment (scripts/setup_env.sh), then run the test suite; arguments go to pytest,
# e.g. bash scripts/test.sh -x tests/test_export.py   (default: -q tests)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
if [ "$#" -eq 0 ]; then set -- tests; fi
# -q unless the arguments choose a verbosity themselves (-qq would drop pytest's closing summary line).
for a in "$@"; do
    case "$a" in -q* | -v* | --quiet | --verbose) exec .venv/bin/python -m pytest "$@" ;; esac
done
exec .venv/bin/python -m pytest -q "$@"
