#!/usr/bin/env bash
# Installs asm_rs (with pandas and matplotlib) into .venv/ and runs the default scene (2D, N = 256, p = 100) into
# runs/default (a fresh run each time; extra arguments go to `asm-rs run`).
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# with what every recipe of the README uses: pandas for pd.read_parquet, matplotlib for figures
.venv/bin/python -m pip install -q -e ".[plot,pandas]"
rm -rf runs/default
.venv/bin/asm-rs run examples/scenes/default_2d.toml --out runs/default "$@"
