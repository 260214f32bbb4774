"""Timing of the 1 kHz path on the R2 scene: the adaptor's tick (gains + VIC law) vs. mj_step.

Both are measured in the same run, interleaved, on the same states, so the printed ratio is robust
to a noisy machine. Set OPENBLAS_NUM_THREADS=1 (threaded BLAS gives multi-ms spikes on 7x7 work).
"""

from __future__ import annotations

import os
import time

import numpy as np


def run_tick_benchmark(ticks: int = 5000, seed: int = 0) -> dict:
    """Run ``ticks`` physics ticks of R2 under the adaptor; print and return the timing figures."""
    from compliantvla.adaptor import Adaptor
    from compliantvla.coach.rules import RuleCoach
    from compliantvla.envs.mujoco.r2_wipe import WipeBoard
    from compliantvla.evaluation.protocol import run_episode  # noqa: F401  (import cost outside the loop)

    env = WipeBoard(render=False)
    env.reset(seed)
    adaptor = Adaptor(RuleCoach(), env.task.impedance_range)
    s = env.robot_state()

    def make_input():
        from compliantvla.coach.base import CoachInput

        return CoachInput(
            s.time_s,
            env.task.instruction,
            s.wrench_base_n.copy(),
            np.zeros(3),
            False,
            np.zeros(3),
            env.task.impedance_range,
        )

    adaptor.reset(s, make_input)
    rng = np.random.default_rng(seed)
    tick_s = np.empty(ticks)
    step_s = np.empty(ticks)
    state_s = np.empty(ticks)
    for i in range(ticks):
        if i % env.ticks_per_step == 0:
            adaptor.set_action(s, np.concatenate([rng.normal(0, 0.2, 3), np.zeros(3), [1.0]]))
        t0 = time.perf_counter()
        s = env.robot_state()
        t1 = time.perf_counter()
        tau = adaptor.tick(s)
        t2 = time.perf_counter()
        env.apply(tau, 1.0)
        env.tick()
        t3 = time.perf_counter()
        state_s[i], tick_s[i], step_s[i] = t1 - t0, t2 - t1, t3 - t2
    env.close()
    res = {
        "ticks": ticks,
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "vic_tick_median_us": float(np.median(tick_s) * 1e6),
        "vic_tick_p99_us": float(np.percentile(tick_s, 99) * 1e6),
        "mj_step_median_us": float(np.median(step_s) * 1e6),
        "mj_step_p99_us": float(np.percentile(step_s, 99) * 1e6),
        "state_read_median_us": float(np.median(state_s) * 1e6),
        "ratio_vic_over_mj_step": float(np.median(tick_s) / np.median(step_s)),
        "realtime_factor": float(1e-3 / np.median(tick_s + step_s + state_s)),
    }
    print(f"R2 scene, {ticks} ticks, OPENBLAS_NUM_THREADS={res['openblas_threads']}")
    print(f"  VIC tick (adaptor gains + law): median {res['vic_tick_median_us']:.0f} us,", end="")
    print(f" p99 {res['vic_tick_p99_us']:.0f} us")
    print(f"  mj_step (step2 + step1):        median {res['mj_step_median_us']:.0f} us,", end="")
    print(f" p99 {res['mj_step_p99_us']:.0f} us")
    print(f"  state read (J, M, wrench):      median {res['state_read_median_us']:.0f} us")
    print(f"  ratio VIC tick / mj_step:       {res['ratio_vic_over_mj_step']:.2f}")
    print(f"  whole tick vs 1 ms budget:      {res['realtime_factor']:.1f}x real time")
    return res
