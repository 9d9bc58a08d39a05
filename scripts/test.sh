#!/usr/bin/env bash
# Install MLRecon with its test dependencies into .venv (if needed) and run the test suite.
# Extra arguments go to pytest. pytest's exit code 5 ("no tests collected") counts as failure here,
# because a suite that runs nothing proves nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import mlrecon, pytest, hypothesis, torch, onnx" 2>/dev/null; then
  echo "test: installing mlrecon[dev] into .venv" >&2
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q -e '.[dev]' 2>&1 | grep -vE "^(WARNING|DEPRECATION)" >&2 || true
fi
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "test: pytest collected no tests (exit 5); treating as failure" >&2
  exit 1
fi
exit "$rc"
