#!/usr/bin/env bash
# The whole test suite. Installs what it needs when missing (a Python venv with onnx,
# onnxruntime and numpy from tests/requirements.txt), then runs every Rust test.
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${MAN_VENV:-$PWD/.venv}"
if ! "$venv/bin/python" -c "import onnx, onnxruntime, numpy" 2>/dev/null; then
  echo "setting up $venv (onnx, onnxruntime, numpy)"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/requirements.txt
fi
export MAN_PYTHON="$venv/bin/python"

cargo test --all-targets
