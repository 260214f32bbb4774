"""The adaptor's motion model (motion.py) and the gain-pipeline changes of issue 10: properties first,
then the real MuJoCo arm (free-space drill, a blocked press held inside the force budget)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from compliantvla import impedance as imp
from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import CoachInput, ImpedanceRange
from compliantvla.coach.rules import RuleCoach
from compliantvla.coach.runner import CoachRunner
from compliantvla.controller import orientation_error, rotvec_to_mat
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.drill import free_space_drill
from compliantvla.motion import (
    ApproachConfig,
    ApproachLimiter,
    EquilibriumTarget,
    MotionConfig,
    directional_mass_kg,
    touch_speed_limit_m_per_s,
)

DT, STEP = 0.001, 0.05
K = np.full(3, 1000.0)
LAM = np.diag([10.0, 5.0, 20.0])


def _target(**kw) -> EquilibriumTarget:
    t = EquilibriumTarget(MotionConfig(enabled=True, **kw), STEP, DT)
    t.reset(np.zeros(3), np.eye(3))
    return t


def _ticks(t: EquilibriumTarget, pos, n=50, in_contact=False, k=K):
    for _ in range(n):
        t.tick(pos, np.eye(3), in_contact, k)


def test_touch_speed_limit_is_the_iso_transient_contact_model():
    v = touch_speed_limit_m_per_s(20.0, 1.7e5, 11.0)
    assert v * math.sqrt(1.7e5 * 11.0) == pytest.approx(20.0)
    assert touch_speed_limit_m_per_s(20.0, 0.0, 11.0) == math.inf
    assert touch_speed_limit_m_per_s(20.0, float("nan"), 11.0) == math.inf


def test_directional_mass_is_the_quadratic_form():
    assert directional_mass_kg(LAM, np.array([0.0, 0.0, -2.0])) == pytest.approx(20.0)
    u = np.array([1.0, 1.0, 0.0])
    assert directional_mass_kg(LAM, u) == pytest.approx(7.5)


def test_goal_integrates_rows_of_a_lagging_arm_up_to_the_lead_bound():
    t = _target(lead_free_m=0.02)
    arm = np.zeros(3)  # the arm does not move at all
    for k in range(1, 4):
        t.set_row(arm, np.eye(3), np.array([0.008, 0.0, 0.0]), np.zeros(3))
        _ticks(t, arm)
        assert t.goal_pos_m[0] == pytest.approx(min(0.008 * k, 0.02))
    # the tick target reached the goal within the step and never passed it
    assert t.pos_m[0] == pytest.approx(0.02)


def test_ramp_stops_at_the_goal():
    t = _target()
    t.set_row(np.zeros(3), np.eye(3), np.array([0.01, -0.005, 0.0]), np.zeros(3))
    xs = []
    for _ in range(80):
        t.tick(np.zeros(3), np.eye(3), False, K)
        xs.append(t.pos_m.copy())
    xs = np.array(xs)
    assert np.all(np.diff(xs[:, 0]) >= -1e-15) and xs[:, 0].max() == pytest.approx(0.01)
    assert xs[:, 1].min() == pytest.approx(-0.005)
    assert xs[25, 0] == pytest.approx(0.005, rel=0.05)  # half way at half the step: a ramp


def test_contact_clips_the_lead_to_the_force_budget():
    t = _target(contact_force_budget_n=20.0)
    k = np.array([400.0, 2000.0, 4000.0])
    arm = np.zeros(3)
    for _ in range(5):  # a policy that keeps pressing 2 cm per row into a wall
        t.set_row(arm, np.eye(3), np.array([0.02, 0.02, 0.02]), np.zeros(3))
        _ticks(t, arm, in_contact=True, k=k)
    assert np.all(k * np.abs(t.pos_m - arm) <= 20.0 + 1e-9)
    assert np.allclose(t.lead_bound_m, np.minimum(0.02, 20.0 / k))
    assert np.all(t.vel_m_per_s == 0.0)  # no feed-forward velocity in contact


def _limiter(**kw) -> ApproachLimiter:
    return ApproachLimiter(ApproachConfig(enabled=True, **kw))


def test_approach_limiter_brakes_each_commanded_axis_to_the_touch_speed():
    lim = _limiter(touch_force_n=20.0, braking_time_s=0.01)
    # a slow row along x and down: both axes guarded
    lim.set_row(np.array([0.004, 0.0, -0.003]), STEP, guarded=False)
    v = np.array([0.05, 0.0, -0.05])
    brake = lim.tick(v, np.zeros(3), False, False, LAM, 1.7e5)
    bx = touch_speed_limit_m_per_s(20.0, 1.7e5, 10.0)
    bz = touch_speed_limit_m_per_s(20.0, 1.7e5, 20.0)
    assert brake[0] == pytest.approx(-(10.0 / 0.01) * (0.05 - bx))
    assert brake[2] == pytest.approx((20.0 / 0.01) * (0.05 - bz))
    assert brake[1] == 0.0 and lim.speed_bound_m_per_s == pytest.approx(bz)
    # moving away from the commanded direction, or below the bound: no brake
    assert not lim.tick(-v, np.zeros(3), False, False, LAM, 1.7e5).any()
    assert not lim.tick(np.array([0.5 * bx, 0, 0]), np.zeros(3), False, False, LAM, 1.7e5).any()


def test_approach_limiter_is_off_for_fast_rows_and_while_touching():
    lim = _limiter()
    lim.set_row(np.array([0.02, 0.0, 0.0]), STEP, guarded=False)  # 40 cm/s: transport
    assert not lim.tick(np.array([0.4, 0, 0]), np.zeros(3), False, False, LAM, 1.7e5).any()
    lim.set_row(np.array([0.02, 0.0, 0.0]), STEP, guarded=True)  # the coach says Approaching
    assert lim.tick(np.array([0.4, 0, 0]), np.zeros(3), False, False, LAM, 1.7e5)[0] < 0
    # touching: nothing braked, and the contact normal is remembered (the force pushes out of it)
    assert not lim.tick(np.array([0.1, 0, 0]), np.array([0, 0, 8.0]), True, True, LAM, 1.7e5).any()
    # off the surface again within the hold: a return into the surface is braked, along -z only
    b = lim.tick(np.array([0.3, 0, -0.1]), np.zeros(3), False, True, LAM, 1.7e5)
    assert b[0] == 0.0 and b[2] > 0
    assert not ApproachLimiter(ApproachConfig()).tick(np.ones(3), np.zeros(3), False, True, LAM, 1e5).any()


def test_orientation_goal_integrates_and_is_clipped():
    t = _target(lead_rot_rad=0.1, integrate_rotation=True)
    for _ in range(4):
        t.set_row(np.zeros(3), np.eye(3), np.zeros(3), np.array([0.0, 0.0, 0.04]))
        _ticks(t, np.zeros(3))
    lead = orientation_error(t.goal_rot, np.eye(3))
    assert np.linalg.norm(lead) == pytest.approx(0.1)
    assert np.linalg.norm(orientation_error(t.rot, np.eye(3))) <= 0.1 + 1e-9
    assert np.allclose(orientation_error(rotvec_to_mat(np.array([0, 0, 0.1])), t.goal_rot), 0.0, atol=1e-9)


def test_orientation_goal_is_rebased_on_the_measured_rotation_by_default():
    t = _target(lead_rot_rad=0.5)
    for _ in range(4):
        t.set_row(np.zeros(3), np.eye(3), np.zeros(3), np.array([0.0, 0.0, 0.04]))
        _ticks(t, np.zeros(3))
    assert np.allclose(orientation_error(t.goal_rot, np.eye(3)), [0, 0, 0.04])


def test_fast_down_filter_takes_decreases_at_once_and_filters_increases():
    f = imp.FirstOrderFilter(np.array([1000.0, 1000.0]), 0.005)
    out = f.step_fast_down(np.array([2000.0, 300.0]))
    assert out[0] == pytest.approx(1005.0) and out[1] == 300.0


def test_orientation_damping_cap_and_bandwidth_scaling():
    d = imp.orientation_damping_from_inertia(np.array([200.0, 5000.0]), np.array([1.0, 0.013]), 0.001)
    assert d[0] == pytest.approx(2 * 0.707 * math.sqrt(200.0))  # below the cap: critical damping
    assert d[1] * 0.001 / 0.013 == pytest.approx(0.5)  # 2 * 0.707 sqrt(65) = 11.4 -> capped at 6.5
    k = np.array([1500.0] * 3) * imp.bandwidth_scale(np.array([47.0, 5.0, 500.0]), 10.0, 20.0)
    assert np.allclose(k, [1500 * 4.7, 1500.0, 1500 * 20])
    assert imp.bandwidth_scale(np.full(3, 50.0), None) is None  # unscaled: K as advised


def test_coach_queries_every_ten_env_steps_with_float_time():
    runner = CoachRunner(RuleCoach(), fallback=RuleCoach(), period_s=0.5, min_latency_s=0.0, lockstep_s=1.0)

    def inp(t):
        return CoachInput(t, "x", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))

    t, asked = 0.0, []
    for step in range(61):
        runner.poll(t)
        if runner.maybe_request(t, lambda t=t: inp(t)):
            asked.append(step)
        runner.poll(t)
        t += 0.05  # float time summed per env step, as the sims do
    assert asked == list(range(0, 61, 10))


# --- on the real MuJoCo arm ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def env():
    e = WipeBoard(render=False)
    yield e
    e.close()


def test_free_space_drill_reads_no_force_and_stays_stable(env):
    """Issue 10's drill on our MuJoCo arm (evaluation/drill.py): |F| < 2 N, no torque saturation,
    nothing non-finite. The wrist sensor carries the hand (0.8 kg): what it reads in free space is
    the hand's inertia: 1.4 N with the motion target's ramp, 5-8 N with the per-step target jump of
    the default target (measured), which is why the default is held to a looser bound here."""
    ramp = free_space_drill(env, AdaptorConfig(motion=MotionConfig(enabled=True)))
    assert ramp.travel_m > 0.05 and ramp.peak_force_n < 2.0, ramp
    assert ramp.saturated_ticks == 0 and ramp.nonfinite_events == 0
    step = free_space_drill(env, AdaptorConfig())
    assert step.saturated_ticks == 0 and step.nonfinite_events == 0
    assert ramp.peak_force_n < step.peak_force_n < 10.0, step


def test_pressing_into_the_table_stays_inside_the_force_budget(env):
    """A policy that keeps commanding 2 cm per env step down into the whiteboard: with the motion
    target the quasi-static force stays near the 20 N budget, whatever the commanded depth."""
    cfg = AdaptorConfig(motion=MotionConfig(enabled=True, contact_force_budget_n=20.0))
    cfg = replace(cfg.for_task(env.task), alpha_soft_threshold_n=25.0)
    ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), cfg)
    down = np.array([0, 0, -0.4, 0, 0, 0, -1.0])
    env.reset(0)
    s = env.robot_state()

    def make_input():
        return CoachInput(
            s.time_s,
            "press",
            s.wrench_base_n.copy(),
            np.zeros(3),
            False,
            np.zeros(3),
            ImpedanceRange(300, 1500),
        )

    ad.reset(s, make_input)
    fz = []
    for _ in range(120):
        s = env.robot_state()
        ad.on_env_step(s.time_s, make_input)
        ad.set_action(s, down)
        for _ in range(env.ticks_per_step):
            s = env.robot_state()
            env.apply(ad.tick(s), -1.0)
            env.tick()
        env.end_step()
        fz.append(abs(env.robot_state().wrench_base_n[2]))
    fz = np.array(fz)
    assert fz.max() > 5.0  # it did reach the surface
    assert np.median(fz[-40:]) <= 22.0, f"held press {np.median(fz[-40:]):.1f} N"


def test_bandwidth_scale_applies_out_of_contact_only(env):
    """LIBERO-style scaling (M_eff / m_ref per axis, at most 5x) in free motion; the coach's own N/m
    as soon as the low-passed force passes the contact onset."""
    env.reset(0)
    s = env.robot_state()
    cfg = AdaptorConfig(reference_mass_kg=1.0, energy_tank=False).for_task(env.task)

    def make_input():
        return CoachInput(0.0, "x", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))

    ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), cfg)
    ad.reset(s, make_input)
    ad.set_action(s, np.zeros(7))
    ad.tick(s)
    scale = np.clip(np.diag(ad.controller.last_lambda)[:3] / 1.0, 1.0, 5.0)
    assert not ad.in_contact
    np.testing.assert_allclose(ad.k_final, ad._k_filter.value * scale)
    s.wrench_base_n[:3] = [0.0, 0.0, 8.0]
    for _ in range(30):  # the 20 ms low-pass passes 5 N
        ad.tick(s)
    assert ad.touching and ad.in_contact
    np.testing.assert_allclose(ad.k_final, ad._k_filter.value * ad.alpha)


def test_rotation_gains_follow_the_wrists_inertia(env):
    """With a reference mass, K_o = 0.15 K * I_o / I_ref (I_ref = 0.15 m_ref, I_o = diag(Lambda)[3:],
    1x-20x) out of contact and 0.15 K in contact; D_o = 2 * 0.707 sqrt(K_o I_o) in both. The
    "translation" mode keeps the first landed rule (the translational scale, unit inertia)."""
    env.reset(0)
    s = env.robot_state()

    def make_input():
        return CoachInput(0.0, "x", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))

    m_ref = 0.05  # R2's wrist (I_o ~0.01-0.06 kg m^2) is then "heavy" against I_ref = 7.5e-3
    cfg = AdaptorConfig(reference_mass_kg=m_ref, energy_tank=False, rotation_scale="inertia").for_task(
        env.task
    )
    ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), cfg)
    ad.reset(s, make_input)
    ad.set_action(s, np.zeros(7))
    ad.tick(s)
    lam = np.diag(ad.controller.last_lambda)
    k_unscaled = ad._k_filter.value * ad.alpha
    rot_scale = np.clip(lam[3:] / (0.15 * m_ref), 1.0, 20.0)
    assert rot_scale.max() > 1.0
    k_o = ad.gains.rot_stiffness_nm_per_rad
    np.testing.assert_allclose(k_o, np.clip(0.15 * k_unscaled * rot_scale, 1.0, 300.0 * rot_scale))
    np.testing.assert_allclose(
        ad.gains.rot_damping_nms_per_rad, 2 * 0.707 * np.sqrt(k_o * lam[3:]), rtol=1e-3
    )
    s.wrench_base_n[:3] = [0.0, 0.0, 8.0]
    for _ in range(30):
        ad.tick(s)
    assert ad.in_contact
    k_o = ad.gains.rot_stiffness_nm_per_rad
    np.testing.assert_allclose(k_o, np.clip(0.15 * ad.k_final, 1.0, 300.0))
    np.testing.assert_allclose(
        ad.gains.rot_damping_nms_per_rad, 2 * 0.707 * np.sqrt(k_o * lam[3:]), rtol=0.05
    )

    old = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), replace(cfg, rotation_scale="translation"))
    s.wrench_base_n[:3] = 0.0
    old.reset(s, make_input)
    old.set_action(s, np.zeros(7))
    old.tick(s)
    np.testing.assert_allclose(
        old.gains.rot_stiffness_nm_per_rad, np.clip(0.15 * old.k_final, 1.0, 300.0 * 5.0)
    )
    np.testing.assert_allclose(
        old.gains.rot_damping_nms_per_rad, 2 * 0.707 * np.sqrt(old.gains.rot_stiffness_nm_per_rad)
    )


def test_orientation_damping_ratio_comes_from_the_task(env):
    """A task's ``orientation_zeta`` (ManiSkill: 2.5) sets D_o = 2 zeta sqrt(K_o I_o) where the gains
    follow the wrist's inertia (capped at D dt / I = 0.5); an explicit config value wins; the
    ManiSkill specs carry it with their reference mass; the MuJoCo tasks' do not."""
    from compliantvla.envs.maniskill import MANISKILL_TASKS

    for t in MANISKILL_TASKS.values():
        assert (t.spec.reference_mass_kg, t.spec.orientation_zeta) == (3.5, 2.5)
    assert env.task.orientation_zeta is None

    env.reset(0)
    s = env.robot_state()

    def make_input():
        return CoachInput(0.0, "x", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))

    task = replace(env.task, reference_mass_kg=0.05, orientation_zeta=2.5, rotation_scale="inertia")
    cfg = AdaptorConfig(energy_tank=False).for_task(task)
    assert cfg.orientation_zeta == 2.5
    assert AdaptorConfig(orientation_zeta=1.0).for_task(task).orientation_zeta == 1.0
    damping = {}
    for zeta_cfg in (cfg, replace(cfg, orientation_zeta=None)):
        ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), zeta_cfg)
        ad.reset(s, make_input)
        ad.set_action(s, np.zeros(7))
        ad.tick(s)
        lam = np.diag(ad.controller.last_lambda)[3:]
        k_o = ad.gains.rot_stiffness_nm_per_rad
        zeta = 0.707 if zeta_cfg.orientation_zeta is None else 2.5
        want = np.minimum(2 * zeta * np.sqrt(k_o * lam), 0.5 * lam / cfg.physics_period_s)
        np.testing.assert_allclose(ad.gains.rot_damping_nms_per_rad, want, rtol=1e-3)
        damping[zeta] = ad.gains.rot_damping_nms_per_rad.copy()
    assert (damping[2.5] > damping[0.707]).any()
    with pytest.raises(ValueError, match="orientation_zeta"):
        AdaptorConfig(orientation_zeta=0.0)


def test_eval_takes_the_papers_range_and_records_it(tmp_path):
    """`--impedance-range 800,1000 --motion-target` reaches the coach and the results' meta."""
    import json
    import subprocess
    import sys

    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "compliantvla.cli",
        "eval",
        "--tasks",
        "R1",
        "--episodes",
        "1",
        "--stages",
        "adaptor",
        "--max-steps",
        "40",
        "--impedance-range",
        "800,1000",
        "--motion-target",
        "--no-plots",
        "--out",
        str(out),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["impedance_range_n_per_m"] == [800.0, 1000.0]
    assert doc["meta"]["adaptor_config"]["motion"]["enabled"] is True
    assert doc["meta"]["alpha_soft_threshold_n"] == 20.0  # the effective value at the 30 N limit
    log = doc["episodes"][0]["advice_log"]
    assert log and all(800.0 <= k <= 1000.0 for e in log for k in e["stiffness_n_per_m"])
    bad = subprocess.run(
        [*cmd[:-2], "--impedance-range", "5", "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "expected MIN,MAX" in bad.stderr


def test_measurement_scripts_run(tmp_path):
    """The README's scripts/strict_table.py, first_touch.py and trip_causes.py on real episodes."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "run"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "compliantvla.cli",
            "eval",
            "--tasks",
            "R2",
            "--episodes",
            "1",
            "--max-steps",
            "120",
            "--no-plots",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    table = subprocess.run(
        [sys.executable, str(root / "scripts/strict_table.py"), str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert table.returncode == 0, table.stderr
    assert "| R2 | 1 | adaptor | 1 |" in table.stdout and "1 kHz trips" in table.stdout
    touch = subprocess.run(
        [sys.executable, str(root / "scripts/first_touch.py"), "R2", "adaptor", "3-3", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert touch.returncode == 0, touch.stdout + touch.stderr
    assert "k_contact" in touch.stdout
    causes = subprocess.run(
        [
            sys.executable,
            str(root / "scripts/trip_causes.py"),
            *("R2", "0-0", "1", "--approach-limit=proximity"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert causes.returncode == 0, causes.stdout + causes.stderr
    assert "R2 sev 1: " in causes.stdout and "episodes trip" in causes.stdout
    subset = subprocess.run(
        [sys.executable, str(root / "scripts/strict_table.py"), str(out), "--seeds", "5-9"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert subset.returncode == 0 and "| R2 |" not in subset.stdout  # the run's seed 0 filtered out
