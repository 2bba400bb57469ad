#!/usr/bin/env bash
# Set up everything facemorph needs on a fresh Debian machine (run as root); safe to run again.
#   1. Debian's libusb-1.0-0 (Open3D imports only with it), skipped when already installed or without apt;
#   2. a virtual environment in .venv (python3.11, else python3), created when missing;
#   3. torch==2.13.0 FIRST (any other request would download a multi-GB CUDA build), then facemorph itself
#      with its test extras, which include the linters (ruff, mypy: pinned in setup.cfg's lint extra): pip install -e '.[test]'.
# Step 3 is skipped when setup.cfg/pyproject.toml are unchanged since the last successful run and the
# environment (run from elsewhere) still imports this checkout's facemorph and torch 2.13.0.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT="$(pwd)"
VENV="$ROOT/.venv"
log() { echo "[setup_env] $*" >&2; }

# 1. System packages.
if dpkg -s libusb-1.0-0 >/dev/null 2>&1; then
    :
elif command -v apt-get >/dev/null 2>&1; then
    log "installing libusb-1.0-0 (needed by open3d)"
    if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
    $SUDO apt-get update -qq || log "apt-get update failed; trying the install anyway"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 \
        || log "WARNING: could not install libusb-1.0-0; 'import open3d' may fail"
else
    log "no apt-get: skipping libusb-1.0-0 (install it yourself if 'import open3d' fails)"
fi

# 2. The virtual environment.
if [ ! -x "$VENV/bin/python" ]; then
    PY="$(command -v python3.11 || command -v python3 || true)"
    if [ -z "$PY" ]; then log "ERROR: neither python3.11 nor python3 found"; exit 1; fi
    log "creating $VENV with $PY"
    if ! "$PY" -m venv "$VENV"; then
        # Debian's python3 needs python3-venv for ensurepip.
        if command -v apt-get >/dev/null 2>&1; then
            rm -rf "$VENV"
            apt-get update -qq || true
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv
            "$PY" -m venv "$VENV"
        else
            exit 1
        fi
    fi
fi
PIP=("$VENV/bin/python" -m pip)

# 3. Python packages.
STAMP="$VENV/.facemorph-setup"
WANT="$(cat setup.cfg pyproject.toml | sha256sum | cut -d' ' -f1) $ROOT"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] \
    && (cd / && "$VENV/bin/python" -c "import os, sys, torch, facemorph
assert torch.__version__.startswith('2.13.0')
assert os.path.samefile(os.path.dirname(facemorph.__file__), os.path.join(sys.argv[1], 'facemorph'))" "$ROOT") 2>/dev/null; then
    log "environment up to date ($VENV)"
    exit 0
fi
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
    log "installing torch==2.13.0"
    "${PIP[@]}" install -q torch==2.13.0
fi
log "installing facemorph[test] (editable)"
"${PIP[@]}" install -q -e '.[test]'
echo "$WANT" >"$STAMP"
log "done ($VENV)"
