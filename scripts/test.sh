#!/usr/bin/env bash
# Set up, then run the whole test suite (the slow end-to-end ones included: they fit in minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OPENBLAS_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/python -m pytest -q "$@"
