#!/usr/bin/env bash
# Set up the environment (scripts/setup_env.sh), then run the checks; arguments go to pytest,
# e.g. bash scripts/test.sh -x tests/test_export.py
# With no arguments (how CI's .ci/run calls it): ruff on facemorph/, tests/, bench/ and scripts/, mypy and the
# docstring examples of facemorph/, then pytest -q tests. The first check that fails stops the script with a message naming it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
PY=.venv/bin/python
if [ "$#" -eq 0 ]; then
    check() {
        local name="$1"; shift
        echo "[test] $name: $*" >&2
        if ! "$@"; then
            echo "[test] FAILED: $name ($*)" >&2
            exit 1
        fi
    }
    check "ruff (lint + import order)" "$PY" -m ruff check facemorph tests bench scripts
    check "mypy" "$PY" -m mypy
    check "doctests" "$PY" -m pytest -q --doctest-modules facemorph
    echo "[test] tests: $PY -m pytest -q tests" >&2
    exec "$PY" -m pytest -q tests
fi
# -q unless the arguments choose a verbosity themselves (-qq would drop pytest's closing summary line).
for a in "$@"; do
    case "$a" in -q* | -v* | --quiet | --verbose) exec "$PY" -m pytest "$@" ;; esac
done
exec "$PY" -m pytest -q "$@"
