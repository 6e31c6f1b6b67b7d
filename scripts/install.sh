#!/usr/bin/env bash
# Set up apekit in ./.venv: the CPU build of torch pinned for this project's machines, apekit
# (editable, with its built-in plugins' entry points) and the test extras.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
# torch==2.13.0: the CPU wheel; a looser spec makes pip fetch a multi-GB CUDA build.
.venv/bin/python -m pip install --quiet "torch==2.13.0" -e ".[dev]"
# The av2 package's metrics module (numpy only) is the cross-check of apekit's metrics in the
# tests; its other dependencies (heavy, unused) are skipped on purpose.
.venv/bin/python -m pip install --quiet --no-deps "av2==0.3.6" "universal-pathlib==0.3.11" "pathlib-abc==0.5.2" "fsspec"
echo "apekit installed in $(pwd)/.venv"
