"""The free-space drill: the adaptor moves and turns the arm at the stand-ins' largest rows with
nothing to touch, on any backend's tick interface, and reports what the wrist sensor read.

Rows: up 5 steps, then +/- 2 cm per env step along x, y, z (6 steps each way) and +/- 0.1 rad per
step about x, y, z (5 steps each way), every move followed by two rows of rest (a policy stops
before it turns back). The sensor carries the hand, so what it reads in free space is the hand's
own inertia: a stable, smooth tracker keeps it small (issue 10's bar: peak |F| < 2 N), an unstable
one shows up as force, torque saturation or non-finite torques.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import CoachInput
from compliantvla.coach.rules import RuleCoach
from compliantvla.controller import FRANKA_TORQUE_LIMIT_NM


@dataclass(frozen=True)
class DrillResult:
    peak_force_n: float  # largest |F_x|, |F_y|, |F_z| at any tick
    saturated_ticks: int  # ticks with any joint torque at its limit
    nonfinite_events: int  # controller ticks with a fault (bad reading; controller.fault_counts)
    travel_m: float  # how far the TCP went from its start (the drill did move)


def drill_rows(translations: bool = True, rotations: bool = True) -> list[np.ndarray]:
    """The drill's action rows (module docstring)."""
    rest = [np.r_[np.zeros(6), -1.0]] * 2
    rows = [np.array([0, 0, 0.4, 0, 0, 0, -1.0])] * 5 + rest
    moves = [(0, 0.4, 6), (1, 0.4, 6), (2, 0.4, 6)] * translations + [
        (3, 0.2, 5),
        (4, 0.2, 5),
        (5, 0.2, 5),
    ] * rotations
    for axis, size, n in moves:
        for sign in (1.0, -1.0):
            r = np.zeros(7)
            r[axis] = size * sign
            r[6] = -1.0
            rows += [r] * n + rest
    return rows + rest * 5


def free_space_drill(
    env, config: AdaptorConfig | None = None, seed: int = 0, rows: list[np.ndarray] | None = None
) -> DrillResult:
    """Run the drill (``rows``: default ``drill_rows()``) on ``env``, reset to ``seed``, with the
    offline rules coach."""
    env.reset(seed)
    task = env.task
    cfg = (config or AdaptorConfig()).for_task(task)
    adaptor = Adaptor(RuleCoach(), task.impedance_range, cfg)
    s = env.robot_state()
    start = s.tcp_pos_base_m.copy()

    def make_input() -> CoachInput:
        st = env.robot_state()
        return CoachInput(
            st.time_s,
            task.instruction,
            st.wrench_base_n.copy(),
            st.jac_base[:3] @ st.dq_rad_per_s,
            False,
            adaptor.commanded_motion_m.copy(),
            task.impedance_range,
            extra={"motion_axis_role": task.motion_axis_role, "task_id": task.task_id},
        )

    adaptor.reset(s, make_input)
    limit = np.asarray(FRANKA_TORQUE_LIMIT_NM)
    peak, saturated, travel = 0.0, 0, 0.0
    for row in drill_rows() if rows is None else rows:
        s = env.robot_state()
        adaptor.on_env_step(s.time_s, make_input)
        adaptor.set_action(s, row)
        for _ in range(task.ticks_per_step):
            s = env.robot_state()
            peak = max(peak, float(np.max(np.abs(s.wrench_base_n[:3]))))
            tau = adaptor.tick(s)
            saturated += int(np.any(np.abs(tau) >= limit[: tau.shape[0]] - 1e-9))
            env.apply(tau, -1.0)
            env.tick()
        env.end_step()
        travel = max(travel, float(np.linalg.norm(env.robot_state().tcp_pos_base_m - start)))
    return DrillResult(peak, saturated, adaptor.controller.nonfinite_events, travel)
