"""Speed-up of ``compliantvla eval --workers 2`` over ``--workers 1``, measured in one run.

    OPENBLAS_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/eval_workers.py
    .venv/bin/python benchmarks/eval_workers.py --tasks R1,R2 --episodes 6 --max-steps 400

Each configuration runs as the command a user types, in its own process (start-up, imports and the
kernels' load counted in both), on our MuJoCo scenes, both stages, no plots; the two record sets must
be equal (timings aside) or the script exits 1. ``compliantvla bench --only eval_workers`` is the same
figure (``bench.workers_figure``). On 2 cores the ceiling is 2x minus the pool's start-up and the tail
(the last episode running alone); other processes on the machine lower it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from compliantvla.bench import format_table, workers_figure


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="R1,R2")
    ap.add_argument("--episodes", type=int, default=20, help="seeds per task and stage")
    ap.add_argument("--max-steps", type=int, default=400, help="env steps per episode at most")
    ap.add_argument("--workers", type=int, default=2, help="the pool size compared with 1 worker")
    args = ap.parse_args()
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    load_before = os.getloadavg()[0]
    fig = workers_figure(tasks, args.episodes, args.max_steps, args.workers)
    print(format_table([fig]))
    # other processes share the cores: a 1-minute load above ~1 before we start means the pool's
    # second worker competes with them, and the speed-up says more about the machine than the pool
    print(f"load average (1 min) before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f}")
    return 0 if math.isfinite(fig.value) else 1


if __name__ == "__main__":
    sys.exit(main())
