"""The adaptor tick's spread beside fixed work of the same length, timed in the same loop.

    OPENBLAS_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/tick_jitter.py [--ticks 6000]

R2 under random rows (``bench.tick_samples``' loop): per tick the state read, the compiled adaptor
tick (timed), a compiled busy loop calibrated to the tick's median (timed), then ``apply`` and one
``mj_step`` (timed). The busy loop does the same arithmetic every call, so its p99 / median is what
the machine (interrupts, a VM's steal, caches cold after ``mj_step``) does to a call that never
changes: the floor under ``vic_tick_p99`` in the same run. Needs numba (the `fast` extra).
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numba
import numpy as np

from compliantvla.bench import _r2_adaptor


@numba.njit
def busy(n: int) -> float:
    acc = 0.0
    for i in range(n):
        acc += math.sqrt(acc + i)
    return acc


def _iterations_for(seconds: float) -> int:
    busy(10)
    n = 1000
    for _ in range(30):
        t0 = time.perf_counter()
        for _ in range(50):
            busy(n)
        dt = (time.perf_counter() - t0) / 50
        n = max(1, round(n * seconds / max(dt, 1e-9)))
        if abs(dt - seconds) < 0.03 * seconds:
            break
    return n


def _loop(ticks: int, n_busy: int, seed: int) -> dict[str, np.ndarray]:
    env, adaptor = _r2_adaptor(seed)
    rng = np.random.default_rng(seed)
    out = {k: np.empty(ticks) for k in ("tick", "busy", "mj_step")}
    s = env.robot_state()
    try:
        for i in range(ticks):
            if i % env.ticks_per_step == 0:
                adaptor.set_action(s, np.concatenate([rng.normal(0, 0.2, 3), np.zeros(3), [1.0]]))
            s = env.robot_state()
            t0 = time.perf_counter()
            tau = adaptor.tick(s)
            t1 = time.perf_counter()
            if n_busy:
                busy(n_busy)
            t2 = time.perf_counter()
            env.apply(tau, 1.0)
            env.tick()
            t3 = time.perf_counter()
            out["tick"][i], out["busy"][i], out["mj_step"][i] = t1 - t0, t2 - t1, t3 - t2
    finally:
        env.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    # the tick's median in this loop first (a short pass), then the busy loop made that long
    first = _loop(min(args.ticks, 1000), 0, args.seed)
    n = _iterations_for(float(np.median(first["tick"])))
    out = _loop(args.ticks, n, args.seed)
    for name in ("tick", "busy", "mj_step"):
        us = out[name] * 1e6
        med, p99 = float(np.median(us)), float(np.percentile(us, 99))
        print(f"{name:8s} median {med:6.1f} us  p99 {p99:6.1f} us  p99/median {p99 / med:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
