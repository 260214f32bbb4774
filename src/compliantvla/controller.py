"""The 1 kHz Cartesian variable impedance law, backend-agnostic (numpy only).

    tau = J^T [K_p e_p - D_p v; K_o e_o - D_o w] + N (k_ns (q_0 - q) - d_ns dq) + c(q, dq) + g(q)

- ``e_p = p_d - p``; ``e_o`` the rotation vector of ``R_d R^T`` (quaternion log with sign continuity),
  both in the base frame; ``[v; w] = J dq``.
- ``N = I - J^T Jbar^T`` with the dynamically consistent inverse ``Jbar = M^-1 J^T Lambda``.
- The non-gravity part is rate-limited (``torque_rate_limit_nm_per_tick``, 1 Nm per tick on Franka);
  the total is saturated to the joint torque limits. Gravity is whatever the backend says it must add
  (MuJoCo: the model's gravity torque; a real Franka adds gravity itself, so its backend passes 0).
- A non-finite input never produces a non-finite torque: the controller holds the last finite command
  and counts the event.

The controller knows nothing about MuJoCo or any simulator: it reads a ``RobotState``
(``formats.py``; re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from compliantvla.formats import RobotState

# The rotation helpers live in rotations.py; re-exported here for code that imported them from here.
from compliantvla.rotations import (  # noqa: F401
    mat_to_quat,
    orientation_error,
    quat_conj,
    quat_log,
    quat_mul,
    rotvec_to_mat,
)

FRANKA_TORQUE_LIMIT_NM = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)


@dataclass(frozen=True)
class ControllerConfig:
    """Knobs of the VIC law; units in names. Defaults are Franka's."""

    torque_limit_nm: tuple[float, ...] = FRANKA_TORQUE_LIMIT_NM
    torque_rate_limit_nm_per_tick: float = 1.0
    nullspace_stiffness_nm_per_rad: float = 10.0
    nullspace_damping_nms_per_rad: float = 2.0 * np.sqrt(10.0)
    max_position_error_m: float | None = None  # serl clips to 0.01; off by default (VLA deltas are larger)
    max_orientation_error_rad: float | None = None


@dataclass
class Gains:
    """The six-axis Cartesian gains applied at one tick (base frame, diagonal)."""

    stiffness_n_per_m: np.ndarray = field(default_factory=lambda: np.full(3, 2000.0))
    damping_ns_per_m: np.ndarray = field(default_factory=lambda: np.full(3, 90.0))
    rot_stiffness_nm_per_rad: np.ndarray = field(default_factory=lambda: np.full(3, 150.0))
    rot_damping_nms_per_rad: np.ndarray = field(default_factory=lambda: np.full(3, 17.0))


class ImpedanceController:
    """Computes joint torques for a Cartesian target and gains; holds the rate limiter's memory."""

    def __init__(self, config: ControllerConfig | None = None, n_joints: int = 7) -> None:
        self.config = config or ControllerConfig()
        self.n = n_joints
        self.torque_limit = np.asarray(self.config.torque_limit_nm[:n_joints], dtype=np.float64)
        self.q_nominal = np.zeros(n_joints)
        self._tau_prev = np.zeros(n_joints)
        self._wrench = np.zeros(6)
        self._verr = np.zeros(6)
        self._eye = np.eye(n_joints)
        self.nonfinite_events = 0
        self.last_error = np.zeros(6)
        self.last_twist = np.zeros(6)
        self.last_lambda = np.eye(6)
        self._minv_jt = np.zeros((n_joints, 6))

    def reset(self, state: RobotState, q_nominal: np.ndarray | None = None) -> None:
        """Start from the current state: posture target, rate limiter seeded with the hold torque."""
        self.q_nominal = np.array(state.q_rad if q_nominal is None else q_nominal, dtype=np.float64)
        self._tau_prev = np.array(state.coriolis_nm, dtype=np.float64)
        self.nonfinite_events = 0

    def prepare(self, state: RobotState) -> np.ndarray:
        """Per-tick dynamics: Lambda = (J M^-1 J^T)^-1 and Jbar. Returns diag(Lambda) (6,) = M_eff.

        Call once per tick before ``compute`` (the adaptor needs M_eff to set the damping first).
        """
        jac = state.jac_base
        self._minv_jt = np.linalg.solve(state.mass_matrix, jac.T)
        self.last_lambda = np.linalg.inv(jac @ self._minv_jt + 1e-6 * np.eye(6))
        return np.diag(self.last_lambda)

    def translational_inertia(self, state: RobotState) -> np.ndarray:
        """(J_p M^-1 J_p^T)^-1 (3, 3): the inertia a point contact meets with the wrist free to turn
        (not the position block of the 6x6 Lambda, which holds the rotation). After ``prepare``."""
        return np.linalg.inv(state.jac_base[:3] @ self._minv_jt[:, :3] + 1e-6 * np.eye(3))

    def effective_mass(self, state: RobotState) -> np.ndarray:
        """Diagonal of Lambda (6,), the M_eff for critical damping."""
        return self.prepare(state).copy()

    def compute(
        self,
        state: RobotState,
        target_pos_base_m: np.ndarray,
        target_rot_base: np.ndarray,
        gains: Gains,
        target_twist: np.ndarray | None = None,
        extra_wrench_base: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint torques (n,) for this tick. ``prepare(state)`` must have run for this state.

        ``target_twist`` (6,) [m/s; rad/s]: the target's own velocity; the damper then acts on the
        velocity error ``v_d - v`` and does not fight commanded motion (None: ``v_d = 0``).
        ``extra_wrench_base`` (6,) [N; Nm]: added to the impedance wrench (the approach brake).
        """
        cfg = self.config
        e = self.last_error
        e[:3] = target_pos_base_m - state.tcp_pos_base_m
        e[3:] = orientation_error(target_rot_base, state.tcp_rot_base)
        if cfg.max_position_error_m is not None:
            np.clip(e[:3], -cfg.max_position_error_m, cfg.max_position_error_m, out=e[:3])
        if cfg.max_orientation_error_rad is not None:
            np.clip(e[3:], -cfg.max_orientation_error_rad, cfg.max_orientation_error_rad, out=e[3:])

        jac = state.jac_base
        twist = jac @ state.dq_rad_per_s
        self.last_twist = twist
        verr = self._verr  # v_d - v, in place (no allocation in the tick)
        if target_twist is None:
            np.negative(twist, out=verr)
        else:
            np.subtract(target_twist, twist, out=verr)
        w = self._wrench
        w[:3] = gains.stiffness_n_per_m * e[:3] + gains.damping_ns_per_m * verr[:3]
        w[3:] = gains.rot_stiffness_nm_per_rad * e[3:] + gains.rot_damping_nms_per_rad * verr[3:]
        if extra_wrench_base is not None:
            w += extra_wrench_base
        tau_task = jac.T @ w

        # Null-space posture: dynamically consistent projector N = I - J^T Jbar^T.
        jbar = self._minv_jt @ self.last_lambda
        tau_ns_raw = (
            cfg.nullspace_stiffness_nm_per_rad * (self.q_nominal - state.q_rad)
            - cfg.nullspace_damping_nms_per_rad * state.dq_rad_per_s
        )
        tau_ns = tau_ns_raw - jac.T @ (jbar.T @ tau_ns_raw)

        tau = tau_task + tau_ns + state.coriolis_nm
        if not np.all(np.isfinite(tau)) or not np.all(np.isfinite(state.gravity_nm)):
            self.nonfinite_events += 1
            tau = self._tau_prev.copy()
        # Rate limit the controller's own torque (gravity is added after, as franka_ros does).
        rl = cfg.torque_rate_limit_nm_per_tick
        tau = self._tau_prev + np.clip(tau - self._tau_prev, -rl, rl)
        self._tau_prev = tau
        g = state.gravity_nm if np.all(np.isfinite(state.gravity_nm)) else np.zeros(self.n)
        return np.clip(tau + g, -self.torque_limit, self.torque_limit)
