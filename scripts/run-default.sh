#!/usr/bin/env bash
# Installs asm_rs into .venv/ and runs the default scene (2D, N = 256, p = 100).
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
.venv/bin/python examples/shear_default.py "$@"
