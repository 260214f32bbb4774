"""The wrist proximity sensor (envs/proximity.py) and the approach limiter's proximity gate."""

import math
from dataclasses import replace

import numpy as np
import pytest

from compliantvla.adaptor import AdaptorConfig
from compliantvla.envs.mujoco.r2_wipe import BOARD_HALF_M, ERASER_HALF_M, WipeBoard
from compliantvla.envs.mujoco.scene import TABLE_TOP_Z_M
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.evaluation.runner import make_coach
from compliantvla.motion import ApproachConfig, ApproachLimiter, touch_speed_limit_m_per_s
from compliantvla.policies.factory import PolicySpec, make_policy

LAM = np.diag([6.0, 6.0, 6.0])
K_CONTACT = 8.0e4


@pytest.fixture(scope="module")
def board():
    env = WipeBoard(render=False)
    env.reset(0)
    yield env
    env.close()


def test_gap_below_the_eraser_is_the_height_above_the_board(board) -> None:
    board.proximity.max_range_m = 2.0
    try:
        s = board.robot_state()
        eraser_bottom = s.tcp_pos_base_m[2] - (0.002 + ERASER_HALF_M[2])  # the pad hangs 1.2 cm below the TCP
        expected = eraser_bottom - (TABLE_TOP_Z_M + 2 * BOARD_HALF_M[2])
        # the hand, the fingers and the eraser are transparent, the mark patches (contype 0) too
        assert board.proximity_m(np.array([0.0, 0.0, -1.0])) == pytest.approx(expected, abs=2e-4)
        assert board.proximity_m(np.array([0.0, 0.0, 1.0])) == math.inf
    finally:
        board.proximity.max_range_m = 0.15


def test_gap_beyond_the_range_and_bad_directions_read_inf(board) -> None:
    assert board.proximity_m(np.array([0.0, 0.0, -1.0])) == math.inf  # ~38 cm > 15 cm range
    assert board.proximity_m(np.zeros(3)) == math.inf
    assert board.proximity_m(np.array([np.nan, 0.0, 0.0])) == math.inf


def _prox_limiter(**kw) -> ApproachLimiter:
    lim = ApproachLimiter(ApproachConfig(enabled=True, gate="proximity", **kw))
    lim.reset()
    return lim


def test_proximity_brake_follows_the_profile_and_only_toward_the_surface() -> None:
    lim = _prox_limiter()
    cfg = lim.config
    down = np.array([0.0, 0.0, -0.2])  # 20 cm/s toward the board
    dirs = lim.proximity_directions(down, 0.0)
    assert dirs is not None and np.allclose(dirs[0], [0, 0, -1])
    lim.set_proximity(np.array([0.01] * len(dirs)), dirs, 0.0)
    brake = lim.tick(down, np.zeros(3), False, False, LAM, K_CONTACT, 0.0)
    v_touch = touch_speed_limit_m_per_s(cfg.touch_force_n, K_CONTACT, 6.0)
    bound = math.sqrt(v_touch**2 + 2 * cfg.braking_decel_m_per_s2 * (0.01 - cfg.proximity_margin_m))
    assert lim.speed_bound_m_per_s == pytest.approx(bound)
    assert brake[2] == pytest.approx(6.0 / cfg.braking_time_s * (0.2 - bound))  # pushes up
    assert np.allclose(lim.guard_dir, [0, 0, -1])
    # moving away from the surface: nothing; touching: nothing; no reading in range: nothing
    assert not lim.tick(-down, np.zeros(3), False, False, LAM, K_CONTACT, 0.0).any()
    assert not lim.tick(down, np.array([0, 0, 8.0]), True, True, LAM, K_CONTACT, 0.0).any()
    lim.set_proximity(np.array([math.inf] * len(dirs)), dirs, 0.0)
    assert not lim.tick(down, np.zeros(3), False, False, LAM, K_CONTACT, 0.0).any()


def test_a_stale_reading_is_dead_reckoned_and_readings_come_at_the_sensor_period() -> None:
    lim = _prox_limiter()
    v = np.array([0.0, 0.0, -0.1])
    dirs = lim.proximity_directions(v, 0.0)
    assert lim.proximity_directions(v, 0.005) is None  # not due before proximity_period_s
    lim.set_proximity(np.array([0.02] * len(dirs)), dirs, 0.0)
    lim.tick(v, np.zeros(3), False, False, LAM, K_CONTACT, 0.0)
    fresh = lim.speed_bound_m_per_s
    lim.tick(v, np.zeros(3), False, False, LAM, K_CONTACT, 0.1)  # 1 cm travelled since the reading
    assert lim.speed_bound_m_per_s < fresh
    assert lim.proximity_directions(v, 0.01) is not None
    assert lim.proximity_directions(np.zeros(3), 0.02) is None  # a still TCP: nothing to look along


def test_a_diagonal_motion_is_read_along_its_axes_too() -> None:
    lim = _prox_limiter()
    dirs = lim.proximity_directions(np.array([0.1, 0.0, -0.02]), 0.0)
    assert dirs is not None and len(dirs) == 3  # the motion, +x, -z
    assert any(np.allclose(u, [0, 0, -1]) for u in dirs)


def test_unknown_gate_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"ApproachConfig\.gate"):
        ApproachConfig(gate="radar")


def test_proximity_gate_slows_a_first_touch_on_the_real_arm() -> None:
    """R2 severity 1 (the stand-in presses too deep): the first touch of the board is slower with
    the proximity gate than without it, and the episode still succeeds."""

    def first_touch_speed(approach: ApproachConfig) -> tuple[float, str]:
        env = WipeBoard(render=False)
        seen: list[float] = []
        tick = env.tick

        def logged_tick() -> None:
            tick()
            s = env.robot_state()
            if not seen and float(np.max(np.abs(s.wrench_base_n[:3]))) > 5.0 and s.time_s > 1.0:
                seen.append(speeds[-3])
            speeds.append(float(np.linalg.norm(s.jac_base[:3] @ s.dq_rad_per_s)))

        speeds: list[float] = [0.0, 0.0, 0.0]
        env.tick = logged_tick  # type: ignore[method-assign]
        cfg = ProtocolConfig(adaptor=replace(AdaptorConfig(), approach=approach))
        policy = make_policy(PolicySpec(), "R2", 1.0, env)
        rec, _, _ = run_episode(env, policy, "adaptor", 2, make_coach("offline", "R2", 2), cfg)
        env.close()
        return seen[0], rec["outcome"]

    v_off, _ = first_touch_speed(ApproachConfig())
    v_on, out_on = first_touch_speed(ApproachConfig(enabled=True, gate="proximity"))
    assert out_on == "success"
    assert v_on < 0.6 * v_off, (v_on, v_off)
