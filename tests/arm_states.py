"""Plausible Panda-like ``RobotState`` readings for the controller's fault and fuzz tests."""

from __future__ import annotations

import numpy as np

from compliantvla.controller import FRANKA_TORQUE_LIMIT_NM
from compliantvla.formats import RobotState
from compliantvla.rotations import rotvec_to_mat

LIM = np.array(FRANKA_TORQUE_LIMIT_NM)


def plausible_arm_state(rng: np.random.Generator, max_joint_speed_rad_per_s: float = 0.5) -> RobotState:
    """SPD M (eigenvalues 0.02-3 kg m^2), bounded J with unit angular columns, gravity up to 0.3 of
    the torque limits, a rotation for the TCP; zero coriolis and wrench."""
    s = RobotState.zeros()
    basis, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    s.mass_matrix[:] = (basis * rng.uniform(0.02, 3.0, 7)) @ basis.T
    s.mass_matrix[:] = 0.5 * (s.mass_matrix + s.mass_matrix.T)
    s.q_rad[:] = rng.uniform(-2.5, 2.5, 7)
    s.dq_rad_per_s[:] = rng.uniform(-max_joint_speed_rad_per_s, max_joint_speed_rad_per_s, 7)
    s.jac_base[:3] = rng.uniform(-0.8, 0.8, (3, 7))
    axes = rng.normal(size=(3, 7))
    s.jac_base[3:] = axes / np.linalg.norm(axes, axis=0)
    s.tcp_pos_base_m[:] = rng.uniform(-0.6, 0.6, 3)
    s.tcp_rot_base[:] = rotvec_to_mat(rng.normal(size=3))
    s.gravity_nm[:] = rng.uniform(-0.3, 0.3, 7) * LIM
    return s
