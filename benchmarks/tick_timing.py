"""Benchmark: VIC tick time vs. mj_step time on the R2 scene, measured in one run.

OPENBLAS_NUM_THREADS=1 python benchmarks/tick_timing.py [--ticks 5000]
"""

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from compliantvla.bench import run_tick_benchmark

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=5000)
    run_tick_benchmark(ticks=ap.parse_args().ticks)
