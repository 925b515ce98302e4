#!/usr/bin/env bash
# Every test, Rust and Python, from a fresh clone: builds into .venv/ inside the clone.
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test]"
echo "== cargo test (asm-core, no Python) =="
cargo test --release -p asm-core
echo "== mypy (the typed package) =="
.venv/bin/python -m mypy
echo "== pytest =="
# one worker per core; a test file stays on one worker, so that its module fixtures are made
# once; the longest files first (test_runs.py alone is about 5 min), so that none ends last
.venv/bin/python -m pytest -q -n auto --dist loadfile tests/test_runs.py tests/test_reproduce.py tests "$@"
