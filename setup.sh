#!/usr/bin/env bash
# Set up hil in ./.venv: the CPU build of torch where there is no NVIDIA GPU, then the package
# with its test tools. Safe to run again; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")"
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
PY=.venv/bin/python
if ! "$PY" -c 'import torch' 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    "$PY" -m pip install --quiet torch            # a GPU machine: the default (CUDA) build
  else
    # No GPU: the small CPU build. 2.13.0 is the release this project pins for CPU machines;
    # machines of this workplace carry its CPU wheel, so pip takes it instead of a CUDA build.
    "$PY" -m pip install --quiet torch==2.13.0
  fi
fi
"$PY" -m pip install --quiet -e '.[test]'
echo "hil is set up in .venv ($("$PY" -c 'import hil; print(hil.__version__)'))"
