#!/usr/bin/env bash
# Set up MLRecon in .venv and run the default pipeline on the bundled default recording
# (simulated on first use), then say where the results are and how to look at them.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "quickstart: creating .venv with $($PY --version)" >&2
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
echo "quickstart: installing mlrecon into .venv" >&2
.venv/bin/python -m pip install -q -e . 2>&1 | grep -vE "^(WARNING|DEPRECATION)" >&2 || true
.venv/bin/mlrecon run "$@"
