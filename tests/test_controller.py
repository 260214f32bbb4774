"""The VIC law on the real Franka model: Jacobian, free-space step, steady contact force, guards."""

import mujoco
import numpy as np
import pytest

from compliantvla import impedance as imp
from compliantvla.coach.base import ImpedanceRange
from compliantvla.controller import (
    Gains,
    ImpedanceController,
    mat_to_quat,
    orientation_error,
    quat_log,
    rotvec_to_mat,
)
from compliantvla.envs.base import TaskSpec
from compliantvla.envs.mujoco.scene import FrankaScene


class Bare(FrankaScene):
    task = TaskSpec("bare", "hold", 100, 20.0, 1000.0, ImpedanceRange(100.0, 2000.0))


@pytest.fixture(scope="module")
def scene():
    s = Bare(render=False)
    yield s
    s.close()


def gains_for(ctrl, state, k):
    k = np.full(3, k)
    m_eff = ctrl.prepare(state)
    ko = imp.orientation_stiffness(k)
    return Gains(k, imp.critical_damping(k, m_eff[:3]), ko, imp.orientation_damping(ko))


def test_jacobian_matches_finite_differences(scene):
    scene.reset(3)
    m, d = scene.model, scene.data
    s = scene.robot_state()
    jac = s.jac_base.copy()
    p0, r0 = s.tcp_pos_base_m.copy(), s.tcp_rot_base.copy()
    q0 = d.qpos.copy()
    eps = 1e-6
    fd = np.zeros((6, 7))
    for j in range(7):
        d.qpos[:] = q0
        d.qpos[j] += eps
        mujoco.mj_kinematics(m, d)
        tcp = m.site("tcp").id
        fd[:3, j] = (d.site_xpos[tcp] - p0) / eps
        fd[3:, j] = orientation_error(d.site_xmat[tcp].reshape(3, 3), r0) / eps
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    assert np.allclose(fd, jac, atol=1e-4)


def test_free_space_step_of_10cm_settles_within_2mm(scene):
    scene.reset(0)
    ctrl = ImpedanceController()
    s = scene.robot_state()
    ctrl.reset(s)
    target = s.tcp_pos_base_m + np.array([0.1, 0.0, 0.0])
    rot = s.tcp_rot_base.copy()
    for _ in range(2000):
        s = scene.robot_state()
        g = gains_for(ctrl, s, 2000.0)
        scene.apply(ctrl.compute(s, target, rot, g), -1.0)
        scene.tick()
    s = scene.robot_state()
    assert np.linalg.norm(target - s.tcp_pos_base_m) < 0.002
    assert np.linalg.norm(orientation_error(rot, s.tcp_rot_base)) < 0.01
    assert np.linalg.norm(s.dq_rad_per_s) < 0.01


def test_pressing_2cm_into_the_table_gives_k_times_e(scene):
    """Steady force = K e within 10 %, and the residual is what joint friction can explain."""
    k = 2000.0
    scene.reset(0)
    ctrl = ImpedanceController()
    s = scene.robot_state()
    ctrl.reset(s)
    rot = s.tcp_rot_base.copy()
    start = s.tcp_pos_base_m.copy()
    # Fingertips reach 9 mm past the TCP: target 2 cm below the contact height.
    press = np.array([0.5, 0.0, 0.009 - 0.02])
    for t in range(4000):
        s = scene.robot_state()
        frac = min(1.0, t / 2000)
        target = start * (1 - frac) + press * frac
        scene.apply(ctrl.compute(s, target, rot, gains_for(ctrl, s, k)), 1.0)
        scene.tick()
    s = scene.robot_state()
    e_z = ctrl.last_error[2]
    f_z = s.wrench_base_n[2]
    assert e_z < -0.015  # really pressing
    expected = -k * e_z
    assert abs(f_z - expected) <= 0.1 * expected
    # Joint Coulomb friction mapped to the TCP bounds the residual.
    jt_pinv = np.linalg.pinv(s.jac_base.T)
    friction_bound = np.abs(jt_pinv[2]) @ scene.model.dof_frictionloss[:7]
    assert abs(f_z - expected) <= friction_bound + 0.5


def test_rate_limit_and_saturation():
    from compliantvla.controller import RobotState

    ctrl = ImpedanceController()
    s = RobotState.zeros()
    s.jac_base[:, :6] = np.eye(6)
    ctrl.reset(s)
    g = Gains(np.full(3, 3000.0), np.zeros(3), np.full(3, 300.0), np.zeros(3))
    ctrl.prepare(s)
    tau1 = ctrl.compute(s, np.array([1.0, 0, 0]), np.eye(3), g)
    assert np.max(np.abs(tau1)) <= 1.0 + 1e-9  # 1 Nm per tick from a zero start
    for _ in range(200):
        ctrl.prepare(s)
        tau = ctrl.compute(s, np.array([1.0, 0, 0]), np.eye(3), g)
    assert tau[0] == pytest.approx(87.0)


def test_non_finite_state_never_gives_non_finite_torque():
    from compliantvla.controller import RobotState

    ctrl = ImpedanceController()
    s = RobotState.zeros()
    s.jac_base[:, :6] = np.eye(6)
    ctrl.reset(s)
    s.dq_rad_per_s[2] = np.nan
    s.gravity_nm[1] = np.inf
    ctrl.prepare(s)
    tau = ctrl.compute(s, np.zeros(3), np.eye(3), Gains())
    assert np.all(np.isfinite(tau)) and ctrl.nonfinite_events == 1


def test_orientation_error_is_shortest_and_sign_continuous():
    rv = np.array([0.0, 0.0, 3.0])
    r = rotvec_to_mat(rv)
    assert np.allclose(orientation_error(r, np.eye(3)), rv, atol=1e-9)
    # 3.3 rad about z is the same as -2.98 rad: the error takes the short way.
    e = orientation_error(rotvec_to_mat(np.array([0, 0, 3.3])), np.eye(3))
    assert np.allclose(e, [0, 0, 3.3 - 2 * np.pi], atol=1e-9)
    q = mat_to_quat(r)
    assert np.allclose(quat_log(q), quat_log(-q))


@pytest.mark.parametrize("null_velocity", [True, False])
def test_nullspace_damping_is_passive_only_on_the_null_velocity(null_velocity):
    """With every Cartesian gain and the posture stiffness at zero, the law's torque is the
    null-space damping alone: N^T D N dq never gives power (dq . tau <= 0); N^T D dq (the earlier
    law) does on some arms (it fed ManiSkill T1's free-space runaway)."""
    from dataclasses import replace

    from arm_states import plausible_arm_state
    from compliantvla.controller import ControllerConfig

    rng = np.random.default_rng(3)
    cfg = replace(
        ControllerConfig(),
        nullspace_stiffness_nm_per_rad=0.0,
        torque_rate_limit_nm_per_tick=1e6,
        nullspace_damp_null_velocity=null_velocity,
    )
    zero = Gains(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    powers = []
    for _ in range(300):
        s = plausible_arm_state(rng)
        s.gravity_nm[:] = 0.0
        ctrl = ImpedanceController(cfg)
        ctrl.reset(s)
        ctrl.prepare(s)
        tau = ctrl.compute(s, s.tcp_pos_base_m, s.tcp_rot_base, zero)
        powers.append(float(s.dq_rad_per_s @ tau))
    if null_velocity:
        assert max(powers) <= 1e-9
    else:
        assert max(powers) > 1e-3, max(powers)
