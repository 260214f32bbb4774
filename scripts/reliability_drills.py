"""Print the measured figures of docs/reliability.md's episode drills (R2, stage adaptor, seed 3).

    .venv/bin/python scripts/reliability_drills.py

The drills are the ones ``tests/test_drills.py`` and ``tests/test_graceful.py`` assert on; this
script runs the same set-ups and prints what they measured, one line per drill.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from compliantvla.coach.base import Advice, CoachInput
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.openpi import OpenPIClient
from test_drills import START, STEPS, FaultyEnv, StepCoach, run, set_wrench
from test_graceful import FAST, serve_dying_policy, state_only


def faulty(scene: WipeBoard, corrupt, ticks: int) -> tuple[dict, dict, np.ndarray]:
    env = FaultyEnv(scene, corrupt, START, START + ticks)
    record, trace = run(env)
    return record, trace, np.array(env.torques)


def main() -> None:
    scene = WipeBoard(render=False)
    clean_rec, clean_tr = run(scene)
    print(
        f"clean: {clean_rec['outcome']}, peak env {max(clean_rec['peak_force_n']):.1f} N, "
        f"1 kHz {max(clean_rec['peak_force_physics_n']):.1f} N"
    )
    step = START // 50

    for name, value, ticks in (("NaN wrench 50 ms", np.nan, 50), ("inf wrench 50 ms", np.inf, 50)):
        rec, tr, tau = faulty(scene, set_wrench(value), ticks)
        print(
            f"{name}: {rec['outcome']}, torque finite {np.isfinite(tau).all()}, max |tau| "
            f"{np.abs(tau).max():.1f} Nm, invalid env samples {rec['invalid_force_samples']}, "
            f"min alpha {tr['alpha'][step : step + 3].min():.2f}"
        )

    for field in ("q_rad", "dq_rad_per_s", "mass_matrix", "coriolis_nm", "gravity_nm", "jac_base"):

        def corrupt(s, tick, field=field):
            getattr(s, field)[...] = np.nan
            return s

        rec, tr, tau = faulty(scene, corrupt, 20)
        jump = np.abs(np.diff(tau[START - 1 : START + 25], axis=0)).max()
        print(
            f"NaN {field} 20 ms: {rec['outcome']}, torque finite {np.isfinite(tau).all()}, largest "
            f"tick-to-tick torque change {jump:.2f} Nm, faults {rec['controller_nonfinite_events']}, "
            f"kinds {rec.get('controller_faults')}"
        )

    rec, tr, tau = faulty(scene, set_wrench([0, 0, 200.0, 0, 0, 0]), 1)
    print(
        f"200 N for 1 ms: {rec['outcome']}, 1 kHz samples over {rec['violation_samples_physics']} "
        f"(clean {clean_rec['violation_samples_physics']}), tripped {rec['force_violation_physics']}, "
        f"alpha at the next env step {tr['alpha'][step, 2]:.2f}, "
        f"after 0.2 s {tr['alpha'][step + 4, 2]:.3f}, "
        f"phase {tr['phase'][step + 1]} (clean {clean_tr['phase'][step + 1]}), "
        f"K_z {tr['stiffness_n_per_m'][step + 5, 2]:.0f} "
        f"(clean {clean_tr['stiffness_n_per_m'][step + 5, 2]:.0f}) N/m"
    )

    rec, tr, tau = faulty(scene, set_wrench([0, 0, 25.0, 0, 0, 0]), 1000)
    print(
        f"stuck at 25 N for 1 s: {rec['outcome']}, "
        f"alpha_z while stuck {tr['alpha'][step + 2 : step + 19, 2].max():.2f}, "
        f"0.2 s after {tr['alpha'][step + 24, 2]:.3f}, tripped {rec['force_violation_physics']}"
    )

    rec, tr = run(scene, StepCoach())
    kc, kf = tr["coach_stiffness_n_per_m"][:, 0], tr["filtered_stiffness_n_per_m"][:, 0]
    hi = int(np.argmax(kc == 3000.0))
    print(
        f"gain step 100 -> 3000 N/m: clamp events {rec['gain_clamp_events']}, K_filt one env step after "
        f"{kf[hi]:.0f}, after 0.5 s {kf[hi + 9]:.0f}, "
        f"after 1 s {kf[hi + 19]:.0f} N/m, largest rise per env "
        f"step {np.diff(kf).max():.0f} N/m, outcome {rec['outcome']}"
    )

    class Down:
        name, needs_images = "vlm:down", False

        def advise(self, inp: CoachInput) -> Advice:
            raise ConnectionError("connection refused")

    class Late:
        name, needs_images = "vlm:late", False

        def advise(self, inp: CoachInput) -> Advice:
            time.sleep(10.0)
            raise TimeoutError

    for coach in (Down(), Late()):
        t0 = time.perf_counter()
        rec, tr = run(scene, coach)
        st = rec["coach_stats"]
        print(
            f"coach {coach.name}: {rec['outcome']} (clean {clean_rec['outcome']}), "
            f"coach field {rec['coach']}, "
            f"steps by source {st['steps_by_source']}, failures {st['failures']}, in flight at end "
            f"{st['in_flight_at_end']}, {STEPS} env steps in {time.perf_counter() - t0:.1f} s wall"
        )

    for stage in ("baseline", "adaptor"):
        with tempfile.TemporaryDirectory() as d:
            proc, port = serve_dying_policy(Path(d), chunks=3)
            try:
                client = OpenPIClient(port=port, obs_adapter=state_only, connect=False, **FAST)
                client.needs_images = False
                rec, tr, _ = run_episode(scene, client, stage, 0, None, ProtocolConfig(max_env_steps=60))
            finally:
                proc.kill()
                proc.wait(10)
        drift = np.linalg.norm(tr["ee_pos_m"][-1] - tr["ee_pos_m"][rec["steps"] - 1]) * 1000
        print(
            f"policy server killed mid-chunk ({stage}): {rec['outcome']} '{rec['reason'][:60]}...', hold "
            f"{rec['hold_steps']} steps, TCP {rec['hold_start_speed_m_per_s']:.3f} -> "
            f"{rec['hold_end_speed_m_per_s']:.4f} m/s, {drift:.1f} mm past the loss, peak env "
            f"{max(rec['peak_force_n']):.1f} N, 1 kHz {max(rec['peak_force_physics_n']):.1f} N"
        )
    scene.close()


if __name__ == "__main__":
    main()
