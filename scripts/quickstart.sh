#!/usr/bin/env bash
# Set up, then run the two-stage evaluation on the embedded defaults (R1, R2; stand-in policy at
# severity 1; offline coach): prints the baseline-vs-adaptor table, writes runs/quickstart/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --core
export OPENBLAS_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/compliantvla eval --tasks R1,R2 --episodes 10 --seed 0 --out runs/quickstart "$@"
