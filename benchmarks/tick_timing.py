"""Benchmark: the adaptor's tick and the state read vs. one mj_step on the R2 scene, in one run.

OPENBLAS_NUM_THREADS=1 python benchmarks/tick_timing.py [--ticks 5000]

The same figures as ``compliantvla bench --only vic_tick,vic_tick_p99,state_read`` (docs/performance.md).
"""

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from compliantvla.bench import run_tick_benchmark

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=5000)
    run_tick_benchmark(ticks=ap.parse_args().ticks)
