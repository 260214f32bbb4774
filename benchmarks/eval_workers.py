"""Speed-up of ``eval --workers 2`` over ``--workers 1`` on a CPU-bound suite, measured in one run.

    OPENBLAS_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python benchmarks/eval_workers.py
    .venv/bin/python benchmarks/eval_workers.py --tasks R1,R2 --episodes 6 --max-steps 200

The suite: our MuJoCo scenes (1 kHz physics, the adaptor's 1 kHz VIC in Python), both stages, no
rendering: every second is CPU. A warm-up episode first (imports, first model compile), then the
same episodes with 1 and with 2 workers (each worker keeps its env: ``runner._EnvCache``); the two
record sets must be equal (timings aside) or the script exits 1. It prints wall times, episodes per
second and the speed-up. On 2 cores the ceiling is 2x minus the pool's start-up and the tail (the
last episode running alone); other processes on the machine lower it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from compliantvla.evaluation.protocol import ProtocolConfig
from compliantvla.evaluation.runner import TIMING_KEYS, EvalConfig, run_eval


def _cpu_s() -> float:
    """CPU seconds of this process and of its reaped children (the pool's workers, once joined)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _timed(cfg: EvalConfig, out: str, stats: dict) -> tuple[float, float, list[dict]]:
    """(wall s, CPU s, records) of one run."""
    t0, c0 = time.perf_counter(), _cpu_s()
    records = run_eval(cfg, out, stats=stats)
    return time.perf_counter() - t0, _cpu_s() - c0, records


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="R1,R2")
    ap.add_argument("--episodes", type=int, default=6, help="seeds per task and stage")
    ap.add_argument("--max-steps", type=int, default=150, help="env steps per episode at most")
    ap.add_argument("--workers", type=int, default=2, help="the pool size compared with 1 worker")
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="alternate the two runs this many times and keep each one's fastest (less noise from "
        "other processes on the machine)",
    )
    args = ap.parse_args()
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    cfg = EvalConfig(
        tasks=tasks,
        episodes=args.episodes,
        seed=0,
        workers=1,
        protocol=ProtocolConfig(max_env_steps=args.max_steps),
    )
    n = len(tasks) * 2 * args.episodes
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        run_eval(replace(cfg, tasks=tasks[:1], episodes=1, protocol=ProtocolConfig(max_env_steps=5)), tmp)
        t1 = tn = float("inf")
        c1 = cn = 0.0
        stats1: dict = {}
        statsn: dict = {}
        for i in range(max(1, args.repeats)):
            dt, cpu, serial = _timed(cfg, os.path.join(tmp, f"w1_{i}"), stats1)
            t1, c1 = min((t1, c1), (dt, cpu))
            dt, cpu, pooled = _timed(replace(cfg, workers=args.workers), os.path.join(tmp, f"wn_{i}"), statsn)
            tn, cn = min((tn, cn), (dt, cpu))
    same = [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in serial] == [
        {k: v for k, v in r.items() if k not in TIMING_KEYS} for r in pooled
    ]
    steps = sum(r["steps"] for r in serial)
    print(
        f"suite: {','.join(tasks)} x 2 stages x {args.episodes} seeds = {n} episodes, {steps} env steps "
        f"(<= {args.max_steps} each), {os.cpu_count()} CPUs"
    )
    best = f", fastest of {args.repeats}" if args.repeats > 1 else ""
    # CPU s / wall s: the cores the run really got (2.0 = both, all the time); below the pool size
    # the machine was shared or the pool idled
    print(
        f"1 worker : {t1:7.2f} s  ({n / t1:.2f} episodes/s{best}; {stats1['env_builds']} env builds; "
        f"CPU {c1:.1f} s = {c1 / t1:.2f} cores busy)"
    )
    print(
        f"{args.workers} workers: {tn:7.2f} s  ({n / tn:.2f} episodes/s{best}; {statsn['env_builds']} env "
        f"builds; CPU {cn:.1f} s = {cn / tn:.2f} cores busy)"
    )
    print(f"speed-up : {t1 / tn:.2f}x  (records identical: {'yes' if same else 'NO'})")
    # other processes share the cores: a 1-minute load above ~1 before we start means the pool's
    # second worker competes with them, and the speed-up says more about the machine than the pool
    print(f"load average (1 min) before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
