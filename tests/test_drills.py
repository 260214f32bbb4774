"""Fault drills on real R2 episodes (issue 12 item 6; docs/reliability.md's table, one test a row).

A ``FaultyEnv`` wraps the real MuJoCo scene and corrupts what the *sensor* reports (the state and the
wrench the adaptor and the force monitors read) at chosen physics ticks; the physics itself is left
alone. Each drill runs the scripted R2 stand-in in stage adaptor beside the same seed without the
fault, and checks what the issue asks: finite torques inside the limits, the episode carries on (or
ends as stated), the fault is counted, and the 1 kHz loop never waits.
"""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from compliantvla.coach.base import Advice, CoachInput, Phase
from compliantvla.coach.rules import RuleCoach
from compliantvla.controller import FRANKA_TORQUE_LIMIT_NM
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.formats import RobotState
from compliantvla.policies.factory import PolicySpec, make_policy

STEPS = 80  # 4 s of episode time: the stand-in reaches the board and wipes
CFG = ProtocolConfig(max_env_steps=STEPS)
SEED = 3


class FaultyEnv:
    """Delegates to ``env``; between ticks ``[start, stop)`` the state it reports is ``corrupt(state,
    tick)`` (a copy: the simulator's own arrays are untouched). Records every torque applied."""

    def __init__(self, env: Any, corrupt: Callable[[RobotState, int], RobotState], start: int, stop: int):
        self._env, self._corrupt, self.start, self.stop = env, corrupt, start, stop
        self.ticks = 0
        self.torques: list[np.ndarray] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int) -> Any:
        self.ticks = 0
        self.torques = []
        return self._env.reset(seed)

    def robot_state(self) -> RobotState:
        s = self._env.robot_state()
        if self.start <= self.ticks < self.stop:
            s = copy.deepcopy(s)
            s = self._corrupt(s, self.ticks)
        return s

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None:
        self.torques.append(np.array(torque_nm, dtype=float))
        self._env.apply(torque_nm, gripper)

    def tick(self) -> None:
        self._env.tick()
        self.ticks += 1


@pytest.fixture(scope="module")
def scene():
    e = WipeBoard(render=False)
    yield e
    e.close()


def run(env: Any, coach: Any = None, cfg: ProtocolConfig = CFG) -> tuple[dict, dict]:
    policy = make_policy(PolicySpec(), "R2", 1.0, env)
    record, trace, _ = run_episode(env, policy, "adaptor", SEED, coach, cfg)
    return record, trace


@pytest.fixture(scope="module")
def clean(scene) -> tuple[dict, dict]:
    return run(scene)


def assert_torques_safe(env: FaultyEnv) -> np.ndarray:
    tau = np.array(env.torques)
    assert tau.size and np.all(np.isfinite(tau)), "a non-finite torque reached the robot"
    assert np.all(np.abs(tau) <= np.array(FRANKA_TORQUE_LIMIT_NM) + 1e-9), np.abs(tau).max(0)
    return tau


def set_wrench(value: Any) -> Callable[[RobotState, int], RobotState]:
    def corrupt(s: RobotState, tick: int) -> RobotState:
        s.wrench_base_n[:] = value
        return s

    return corrupt


# --- sensor faults -------------------------------------------------------------------------------

START = 1500  # 1.5 s in: the TCP is moving toward the board


@pytest.mark.parametrize("value", [np.nan, np.inf], ids=["nan", "inf"])
def test_non_finite_wrench_for_50_ms(scene, clean, value: float) -> None:
    env = FaultyEnv(scene, set_wrench(value), START, START + 50)
    record, trace = run(env)
    assert_torques_safe(env)
    assert record["outcome"] != "error", record["reason"]
    assert record["invalid_force_samples"] == 1  # the env-rate sample that fell in the 50 ms
    assert record["force_violation_physics"] is False and record["force_violation_env"] is False
    assert np.all(np.isfinite(trace["stiffness_n_per_m"])) and np.all(np.isfinite(trace["alpha"]))
    assert record["outcome"] == clean[0]["outcome"]
    # no lasting mark: 0.25 s after the fault, alpha is 1 again wherever the clean run's is
    after = START // 50 + 6
    free = clean[1]["alpha"][after:] > 0.999
    assert np.all(trace["alpha"][after:][free] > 0.99)


@pytest.mark.parametrize("field", ["q_rad", "dq_rad_per_s", "mass_matrix", "coriolis_nm", "gravity_nm"])
def test_non_finite_state_for_20_ms(scene, clean, field: str) -> None:
    def corrupt(s: RobotState, tick: int) -> RobotState:
        getattr(s, field)[...] = np.nan
        return s

    env = FaultyEnv(scene, corrupt, START, START + 20)
    record, trace = run(env)
    tau = assert_torques_safe(env)
    assert record["outcome"] != "error", record["reason"]
    assert record["controller_nonfinite_events"] >= 1
    # no kick: within the fault the torque moves at most the rate limit per tick (plus gravity's change)
    jump = np.abs(np.diff(tau[START - 1 : START + 25], axis=0)).max()
    assert jump < 5.0, jump
    after = START // 50 + 20
    assert np.linalg.norm(trace["ee_pos_m"][after] - clean[1]["ee_pos_m"][after]) < 0.02


def test_a_200_n_spike_for_1_ms(scene, clean) -> None:
    """One 1 ms sample of 200 N: the 1 kHz verdict needs 3 in a row, so it does not trip; alpha drops
    K for that tick and recovers within 0.2 s. The spike only ever softens the arm: the offline
    coach reads it as contact (its evidence is a 20 ms low-pass of |F|: 200 N for 1 ms reads ~10 N)
    and stays in Contact (K_z 300 N/m), where the clean run stays in Free_motion."""
    env = FaultyEnv(scene, set_wrench([0.0, 0.0, 200.0, 0.0, 0.0, 0.0]), START, START + 1)
    record, trace = run(env)
    assert_torques_safe(env)
    assert record["violation_samples_physics"] == clean[0]["violation_samples_physics"] + 1
    assert record["force_violation_physics"] is False and record["outcome"] == clean[0]["outcome"]
    k, k_clean = trace["stiffness_n_per_m"], clean[1]["stiffness_n_per_m"]
    step = START // 50
    np.testing.assert_array_equal(k[:step], k_clean[:step])
    # never stiffer than without the spike: the coach's K after the gain filter (K_final also scales
    # with the arm's effective mass out of contact, and the two runs' arms part after the spike)
    kf, kf_clean = trace["filtered_stiffness_n_per_m"], clean[1]["filtered_stiffness_n_per_m"]
    assert np.all(kf[step:] <= kf_clean[step:] + 1e-6)
    assert np.all(trace["alpha"][step + 4 :] > 0.99)  # alpha is back within 0.2 s (tau 50 ms)
    assert trace["phase"][step + 1] == "Contact" and clean[1]["phase"][step + 1] == "Free_motion"


def test_a_stuck_wrench_sensor_for_1_s(scene, clean) -> None:
    """The sensor freezes at 25 N (under the limit) for 1 s: alpha softens the arm while it reads 25 N,
    nothing trips, the arm keeps tracking, and the gains come back when the reading does."""
    env = FaultyEnv(scene, set_wrench([0.0, 0.0, 25.0, 0.0, 0.0, 0.0]), START, START + 1000)
    record, trace = run(env)
    assert_torques_safe(env)
    assert record["outcome"] != "error" and record["force_violation_physics"] is False
    step = START // 50
    # alpha(25 N) = 1 - 0.8 (25 - 20) / (30 - 20) = 0.6 while it reads 25 N
    np.testing.assert_allclose(trace["alpha"][step + 2 : step + 19, 2], 0.6)
    assert np.all(trace["alpha"][step + 24 :, 2] > 0.99)  # back 0.2 s after the reading is


# --- the coach -----------------------------------------------------------------------------------


class StepCoach:
    """Answers K = 100 N/m, then from the third reply on 3000 N/m on every axis (one reply's step)."""

    name = "step"
    needs_images = False
    deterministic = True

    def __init__(self) -> None:
        self.calls = 0

    def advise(self, inp: CoachInput) -> Advice:
        self.calls += 1
        k = 100.0 if self.calls <= 2 else 3000.0
        return Advice(
            Phase.FREE_MOTION, np.full(3, k), np.full(3, 2 * 0.7 * np.sqrt(k * 3.0)), "drill", "step"
        )


def test_a_gain_step_100_to_3000_in_one_reply(scene) -> None:
    """A coach object's advice is clamped to the hardware range (10-3000 N/m; a VLM coach clamps to
    the task's range itself). The drop to 100 passes at once (the safe direction); the step up to
    3000 goes through the 0.2 s filter: 22 % of the step per env step (1 - 0.995^50)."""
    record, trace = run(scene, StepCoach())
    k_coach = trace["coach_stiffness_n_per_m"][:, 0]
    k = trace["filtered_stiffness_n_per_m"][:, 0]
    assert record["gain_clamp_events"] == 0 and k_coach.min() == 100.0 and k_coach.max() == 3000.0
    first_low = int(np.argmax(k_coach == 100.0))
    assert k[first_low] == 100.0  # the decrease: at once
    first_high = int(np.argmax(k_coach == 3000.0))
    assert np.all(k[:first_high] <= 100.0 + 1e-9) or first_low > 0
    np.testing.assert_allclose(k[first_high], 100.0 + (1 - 0.995**50) * 2900.0, rtol=1e-3)
    assert np.diff(k).max() <= (1 - 0.995**50) * 2900.0 + 1e-6
    assert k[first_high + 19] > 2900.0  # within 1 s


def test_coach_down_garbage_and_late_never_stop_the_episode(scene, clean) -> None:
    """A coach whose requests fail (down), answer garbage, or hang: the fallback drives, the env
    step never waits on it, and the record says so."""

    class Down:
        name, needs_images = "vlm:down", False

        def advise(self, inp: CoachInput) -> Advice:
            raise ConnectionError("connection refused")

    class Garbage:
        name, needs_images = "vlm:garbage", False

        def advise(self, inp: CoachInput) -> Advice:
            return "not advice"  # type: ignore[return-value]

    class Late:
        name, needs_images = "vlm:late", False

        def __init__(self) -> None:
            self.release = threading.Event()

        def advise(self, inp: CoachInput) -> Advice:
            self.release.wait(10.0)  # 10 s late
            return RuleCoach().advise(inp)

    late = Late()
    for coach in (Down(), Garbage(), late):
        t0 = time.perf_counter()
        record, _trace = run(scene, coach)
        wall = time.perf_counter() - t0
        stats = record["coach_stats"]
        assert record["outcome"] == clean[0]["outcome"], (coach.name, record["reason"])
        assert record["coach"] == "fallback:offline-rules-v1" and record["coach_configured"] == coach.name
        assert stats["steps_by_source"]["fallback"] == STEPS and stats["replies"] == 0
        assert wall < 8.0, (coach.name, wall)  # the 10 s stall never held the loop
    late.release.set()
    assert stats["in_flight_at_end"] == 1


def test_a_singular_mass_matrix_on_one_tick(scene, clean) -> None:
    """M = 0 on physics tick 1500 (before issue 12: LinAlgError, the episode ended as error)."""

    def corrupt(s: RobotState, tick: int) -> RobotState:
        s.mass_matrix[...] = 0.0
        return s

    env = FaultyEnv(scene, corrupt, START, START + 1)
    record, _ = run(env)
    assert_torques_safe(env)
    assert record["outcome"] == clean[0]["outcome"] and record["steps"] == clean[0]["steps"]
    assert record["controller_faults"] == {"singular_mass": 1}
