"""ManiSkill3 backend (envs/maniskill.py) and its stand-ins: conventions, dynamics, episodes.

Skips cleanly where ManiSkill or a usable Vulkan driver is absent. The default run builds one T1 and
one T2 env and runs one clean T2 baseline episode (~7 s); the other episodes are marked slow.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mani_skill")

from compliantvla.controller import Gains, ImpedanceController, orientation_error
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.evaluation.runner import make_env, validate_tasks
from compliantvla.policies.scripted.registry import stand_in


def _build(task_id: str, render: bool = False):
    from compliantvla.envs.maniskill import ManiSkillVulkanError

    try:
        return make_env(task_id, render=render)
    except ManiSkillVulkanError as err:  # SAPIEN without a Vulkan device
        pytest.skip(str(err))


@pytest.fixture(scope="module")
def t1():
    env = _build("T1")
    yield env
    env.close()


@pytest.fixture(scope="module")
def t2():
    env = _build("T2")
    yield env
    env.close()


def test_tasks_are_registered_without_importing_maniskill_for_validation():
    validate_tasks(("T1", "T2", "T2b", "R1"))
    with pytest.raises(ValueError, match="T1"):
        validate_tasks(("T9",))


def test_spec_rates_and_limits(t1, t2):
    assert t1.u.sim_freq == 1000 and t1.u.control_freq == 20
    assert t1.task.ticks_per_step == 50
    assert t1.task.max_env_steps == 100 and t2.task.max_env_steps == 200
    # no camera is rendered without render=True (the offline coach never asks for images)
    assert t1.u.obs_mode == "none" and t1.render() == {}


def test_tcp_jacobian_matches_finite_differences(t1):
    t1.reset(0)
    s = t1.robot_state()
    q0 = s.q_rad.copy()
    jac = s.jac_base.copy()
    eps = 1e-4
    fd = np.zeros((6, 7))
    for i in range(7):
        qa, qb = q0.copy(), q0.copy()
        qa[i] += eps
        qb[i] -= eps
        pa, ra = t1.forward_kinematics(qa)
        pb, rb = t1.forward_kinematics(qb)
        fd[:3, i] = (pa - pb) / (2 * eps)
        fd[3:, i] = orientation_error(ra, rb) / (2 * eps)
    assert np.abs(fd - jac).max() < 2e-3
    p, r = t1.forward_kinematics(q0)
    assert np.allclose(p, s.tcp_pos_base_m, atol=1e-5) and np.allclose(r, s.tcp_rot_base, atol=1e-5)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_baseline_rotation_and_translation_follow_our_action_convention(t1, axis):
    """A +rotvec row about a base axis turns the TCP that way (pd_ee_delta_pose's sign is flipped)."""
    t1.reset(0)
    r0 = t1.robot_state().tcp_rot_base.copy()
    p0 = t1.robot_state().tcp_pos_base_m.copy()
    row = np.zeros(7)
    row[6] = -1.0
    row[3 + axis] = 0.1
    row[axis] = 0.4
    for _ in range(3):
        t1.step_baseline(row)
    s = t1.robot_state()
    turn = orientation_error(s.tcp_rot_base, r0)
    move = s.tcp_pos_base_m - p0
    assert turn[axis] > 0.02 and abs(turn[axis]) > 3 * np.abs(np.delete(turn, axis)).max()
    assert move[axis] > 0.01


def test_free_space_wrench_is_zero_and_table_push_reads_upward(t1):
    """Wrench = force the environment applies on the hand: pressing down on the table reads +z."""
    t1.reset(0)
    ctrl = ImpedanceController()
    s = t1.robot_state()
    ctrl.reset(s)
    k = 800.0
    gains = Gains(
        stiffness_n_per_m=np.full(3, k),
        damping_ns_per_m=np.full(3, 80.0),
        rot_stiffness_nm_per_rad=np.full(3, 120.0),
        rot_damping_nms_per_rad=np.full(3, 8.0),
    )
    rot0 = s.tcp_rot_base.copy()
    # to a free spot of the table near the base, down to 3 cm above it, then 2 cm into it
    target = np.array([0.3, 0.0, 0.1])
    free = []
    for z_m, ticks in ((0.1, 1500), (0.03, 1500), (-0.02, 1500)):
        target[2] = z_m
        for _ in range(ticks):
            s = t1.robot_state()
            ctrl.prepare(s)
            t1.apply(ctrl.compute(s, target, rot0, gains), 1.0)  # fingers closed: a flat tip
            t1.tick()
            if z_m == 0.03:
                free.append(s.wrench_base_n[:3].copy())
    s = t1.robot_state()
    assert np.abs(np.array(free[-200:])).max() < 1e-6
    f_z = float(s.wrench_base_n[2])
    expected = k * (s.tcp_pos_base_m[2] - target[2])
    assert f_z > 2.0
    assert abs(f_z - expected) < 0.35 * expected + 1.0


def test_observation_layout_for_policies(t2):
    obs = t2.reset(3)
    assert obs.state.shape == (8,) and obs.joint_pos_rad.shape == (7,)
    assert np.isclose(obs.gripper_opening_m, obs.state[6] + obs.state[7])
    assert np.allclose(obs.ee_pos_base_m, obs.state[:3])
    pv = obs.privileged
    for key in ("charger_pos", "charger_rot", "goal_pos", "goal_rot", "charger_base_pos"):
        assert key in pv
    # base frame: the robot root sits at world x = -0.615, so the charger (world x < 0) is in front
    assert 0.3 < pv["charger_pos"][0] < 0.7


def test_assembling_kits_without_assets_names_the_missing_directory(monkeypatch, tmp_path):
    import mani_skill

    from compliantvla.envs.maniskill import ManiSkillAssetsMissingError

    monkeypatch.setattr(mani_skill, "ASSET_DIR", tmp_path)
    with pytest.raises(ManiSkillAssetsMissingError, match=str(tmp_path / "tasks" / "assembling_kits")):
        make_env("T2b")


def test_t2_clean_baseline_episode_succeeds(t2):
    record, trace, _ = run_episode(t2, stand_in("T2", 0.0), "baseline", 0, None, ProtocolConfig())
    assert record["outcome"] == "success", record["reason"]
    assert record["steps"] < t2.task.max_env_steps
    assert record["task_metrics"]["ik_failures"] == 0
    assert trace["wrench_n"].shape == (record["steps"], 6)


@pytest.mark.slow
@pytest.mark.parametrize("task_id", ["T1", "T2"])
def test_adaptor_stage_runs_clean_episode(task_id, t1, t2):
    from compliantvla.coach.factory import build_coach

    env = t1 if task_id == "T1" else t2
    seed = 0
    record, trace, _ = run_episode(
        env, stand_in(task_id, 0.0), "adaptor", seed, build_coach("offline", task_id, seed)
    )
    assert record["outcome"] in ("success", "timeout"), record["reason"]
    assert np.isfinite(trace["wrench_n"]).all()
    assert record["stiffness_by_phase"]
    if task_id == "T2":
        assert record["outcome"] == "success"


@pytest.mark.slow
def test_rendered_observation_feeds_the_rdt_request():
    from compliantvla.policies.rdt import rdt_request

    env = _build("T2", render=True)
    try:
        env.reset(0)
        obs = env.observe(images=True)
        for cam in ("wrist", "overview"):
            img = obs.images[cam]
            assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
            assert img.std() > 1.0  # not blank
        req = rdt_request(obs, None)
        assert req["observation/qpos"].shape == (8,)
        assert req["observation/exterior_image"].shape == obs.images["overview"].shape
    finally:
        env.close()


@pytest.mark.slow
def test_t1_stand_in_clean_baseline_success_rate(t1):
    """The issue's bar: the clean T1 stand-in inserts the peg in >= 80 % of seeds 0-9 in one stage
    (measured 10/10 through pd_ee_delta_pose; the 3 mm-clearance hole leaves no slack)."""
    wins = 0
    for seed in range(10):
        record, _, _ = run_episode(t1, stand_in("T1", 0.0), "baseline", seed, None, ProtocolConfig())
        wins += record["outcome"] == "success"
    assert wins >= 8


@pytest.mark.slow
def test_adaptor_episode_does_not_depend_on_earlier_episodes(t2):
    """T2 adaptor seed 3 took 117 steps in a fresh env and timed out after seeds 0-2 before the env
    rebuilt its scene at every reset."""
    from compliantvla.coach.factory import build_coach

    def episode(seed: int) -> tuple[str, int]:
        rec, _, _ = run_episode(t2, stand_in("T2", 0.0), "adaptor", seed, build_coach("offline", "T2", seed))
        return rec["outcome"], rec["steps"]

    first = episode(3)
    for seed in range(3):
        episode(seed)
    assert episode(3) == first


@pytest.mark.slow
def test_free_space_drill_is_stable(t1):
    """Issue 10's drill (2 cm / 0.1 rad per env step, nothing touched) with the default adaptor and
    with the motion target: the contact wrench reads nothing, no torque saturates (measured: 0 N,
    0 ticks; the arm travels ~8 cm)."""
    from compliantvla.adaptor import AdaptorConfig
    from compliantvla.evaluation.drill import free_space_drill
    from compliantvla.motion import MotionConfig

    for cfg in (AdaptorConfig(), AdaptorConfig(motion=MotionConfig(enabled=True))):
        r = free_space_drill(t1, cfg)
        assert r.travel_m > 0.05 and r.peak_force_n < 2.0, r
        assert r.saturated_ticks == 0 and r.nonfinite_events == 0, r
