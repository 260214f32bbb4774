"""The 1 kHz Cartesian variable impedance law, backend-agnostic (numpy only).

    tau = J^T [K_p e_p - D_p v; K_o e_o - D_o w] + N (k_ns (q_0 - q) - d_ns dq) + c(q, dq) + g(q)

- ``e_p = p_d - p``; ``e_o`` the rotation vector of ``R_d R^T`` (quaternion log with sign continuity),
  both in the base frame; ``[v; w] = J dq``.
- ``N = I - J^T Jbar^T`` with the dynamically consistent inverse ``Jbar = M^-1 J^T Lambda``;
  ``Lambda = (J M^-1 J^T + 1e-6 I)^-1`` (damped least squares: finite at kinematic singularities).
- The non-gravity part is rate-limited (``torque_rate_limit_nm_per_tick``, 1 Nm per tick on Franka);
  the total is saturated to the joint torque limits. Gravity is whatever the backend says it must add
  (MuJoCo: the model's gravity torque; a real Franka adds gravity itself, so its backend passes 0),
  added after the rate limiter as franka_ros does. The limiter's memory is kept inside what can be
  output, ``[-limit - g, limit - g]``, so a long hold at the limit does not wind it up: when the
  target reverses, the output leaves the limit on the next tick.

Any reading (issue 12). ``prepare`` and ``compute`` never raise, never return a non-finite torque and
never exceed the torque limits, whatever values the state, target, gains, twist or wrench hold (in
the shapes ``RobotState`` documents). Every input is checked at every tick against finite physical
bounds (the constants below; ``ControllerConfig`` carries them): one vectorised test on the normal
path, a per-input diagnosis only on a tick that fails it. A failed check is a *fault*:
``fault_counts`` counts them per kind (``FAULT_KINDS``), ``nonfinite_events`` counts the ticks with
at least one fault (before issue 12: the ticks that did not run the law), ``last_fault`` says what
the last one was. The responses:

- ``"nonfinite_input"`` / ``"absurd_input"``: q, dq, the TCP pose, the Jacobian, coriolis, the target,
  the gains (negative ones included), the target twist or the extra wrench non-finite / out of bounds.
  ``"nonfinite_torque"``: the law's output non-finite although every input passed (a backstop that
  in-bound inputs cannot reach). The tick does not trust the reading. Safe response: the
  controller's own torque steps toward zero by the rate limit (12 Nm to 0 in 12 ticks at 1 Nm per
  tick: no jolt, and no torque held on a stale command), gravity compensation stays on (the last
  good gravity if this one is bad too). The arm goes limp, gravity-compensated, until the readings
  are good again; the law then resumes from the ramped torque through the rate limiter.
- ``"singular_mass"``: ``np.linalg.solve(M, J^T)`` failed (singular M), gave a ``diag(Lambda)``
  outside ``[min, max]_effective_inertia`` (the cheap conditioning check, on what the law uses: an
  ill-conditioned or indefinite M shows as a near-zero, negative or huge inertia; NaN fails it), or
  M's trace exceeds ``n * max_joint_inertia_kg_m2``.
  M only shapes Lambda (the adaptor's damping) and the null-space projector and changes little in
  a millisecond, so the law runs on the last good M; before any good M was seen, on a regularised
  solve (the symmetric part of M with its eigenvalues raised to ``max / MAX_MASS_CONDITION``);
  then on unit inertia. Where even that gives no usable Lambda (a J in bounds but degenerate),
  the safe response above.
- ``"nonfinite_gravity"`` / ``"absurd_gravity"``: the law runs with the last good gravity (it
  changes by well under 1 % per tick at the arm's top joint speed); zeros if none was seen since
  ``reset``. Dropping it would jump the torque by the whole gravity load (23 Nm on the Panda's
  joint 4 at R2's home pose).

``reset`` reads coriolis and gravity to seed the rate limiter: a bad reading there is counted the
same way and seeds zero; a bad ``q`` there leaves the posture target to the first good ``q``.

The controller knows nothing about MuJoCo or any simulator: it reads a ``RobotState``
(``formats.py``; re-exported here).
"""

from __future__ import annotations

import math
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

# --- plausibility bounds of a reading ------------------------------------------------------------
# Each lies far outside what the arm does (the free-space drill on R2, ManiSkill T1 and LIBERO T4
# stays below 1/4 of each, above 100x the inertia floor; rotation entries are within [-1, 1] by
# definition) and keeps every product of the law finite.

# No revolute joint of an arm this drives turns beyond +/- 2 pi (Panda: +/- 2.9 rad); twice that.
MAX_JOINT_ANGLE_RAD = 4.0 * math.pi
# The Panda's top joint speed is 2.6 rad/s (drills: < 1.3); ~4x that is not motion the arm makes.
MAX_JOINT_SPEED_RAD_PER_S = 10.0
# TCP and target positions, the linear Jacobian [m/rad]: the Panda reaches 0.86 m; nothing here 10 m.
MAX_REACH_M = 10.0
# Entries of a rotation matrix and of the angular Jacobian (unit joint axes) lie in [-1, 1].
ROTATION_TOLERANCE = 1e-3
# The arm's own bias torques (coriolis, gravity) stay within its joint torque limits wherever it can
# go (the limits are sized to carry arm and payload; drills: < 0.27 of the limit); a reading above
# twice the limit is not a state of the arm.
MAX_BIAS_TORQUE_FACTOR = 2.0
# The result of the solve with M: the operational-space inertia diag(Lambda) [kg; kg m^2] between
# 1e-4 (the lightest hand and wrist: drills >= 0.012 about the wrist, 0.07 kg and up along x, y, z)
# and twice the regularisation's cap 1 / 1e-6 (a Lambda above it comes from an M that is not
# positive definite).
MIN_EFFECTIVE_INERTIA = 1e-4
LAMBDA_REGULARISATION = 1e-6  # the damped-least-squares term added to J M^-1 J^T [1/kg]
MAX_EFFECTIVE_INERTIA = 2.0 / LAMBDA_REGULARISATION
# The mass matrix's diagonal [kg m^2] (the Panda with LIBERO's armature: <= 7.3), checked on its trace.
MAX_JOINT_INERTIA_KG_M2 = 100.0
# The regularised solve (no good M seen yet) raises M's eigenvalues to at least max / this
# (the Panda's M: condition number 9 to 460 in the drills).
MAX_MASS_CONDITION = 1e6
DEFAULT_JOINT_INERTIA_KG_M2 = 1.0  # the unit-inertia fallback when M has nothing positive to keep
# Gains (N/m, N s/m, Nm/rad, Nm s/rad): non-negative and below 1e7, over 100x anything the adaptor
# sets (3000 N/m x a bandwidth scale of at most 20; critical damping on Lambda's 1e6 kg cap).
MAX_GAIN_SI = 1e7
# Target twist: 10 m/s and 100 rad/s (the Panda's TCP: 1.7 m/s, 2.5 rad/s; the equilibrium
# target's ramp stays below 0.1 rad per 50 ms step, 2 rad/s).
MAX_TARGET_SPEED_M_PER_S = 10.0
MAX_TARGET_ANGULAR_SPEED_RAD_PER_S = 100.0
# Extra wrench (the approach brake) [N; Nm]: 1e6, ~1000x what a joint limit gives at a 0.1 m lever.
MAX_EXTRA_WRENCH = 1e6

FAULT_KINDS: tuple[str, ...] = (
    "nonfinite_input",
    "absurd_input",
    "singular_mass",
    "nonfinite_gravity",
    "absurd_gravity",
    "nonfinite_torque",
)


@dataclass(frozen=True)
class ControllerConfig:
    """Knobs of the VIC law; units in names. Defaults are Franka's."""

    torque_limit_nm: tuple[float, ...] = FRANKA_TORQUE_LIMIT_NM
    torque_rate_limit_nm_per_tick: float = 1.0
    nullspace_stiffness_nm_per_rad: float = 10.0
    nullspace_damping_nms_per_rad: float = 2.0 * np.sqrt(10.0)
    # Damp the null-space velocity (I - Jbar J) dq, not dq: the torque N^T D N dq is symmetric
    # positive semi-definite (passive). N^T D dq is not; on ManiSkill's light wrist (M_77 = 0.012
    # kg m^2, no armature) it fed the free-space runaway (T1 clean seeds 0-9: 4 runaways -> 0).
    nullspace_damp_null_velocity: bool = True
    max_position_error_m: float | None = None  # serl clips to 0.01; off by default (VLA deltas are larger)
    max_orientation_error_rad: float | None = None
    # plausibility bounds of a reading (module docstring); a reading outside them is a fault
    max_joint_angle_rad: float = MAX_JOINT_ANGLE_RAD
    max_joint_speed_rad_per_s: float = MAX_JOINT_SPEED_RAD_PER_S
    max_reach_m: float = MAX_REACH_M
    max_bias_torque_factor: float = MAX_BIAS_TORQUE_FACTOR
    max_joint_inertia_kg_m2: float = MAX_JOINT_INERTIA_KG_M2
    min_effective_inertia: float = MIN_EFFECTIVE_INERTIA
    max_effective_inertia: float = MAX_EFFECTIVE_INERTIA
    max_gain_si: float = MAX_GAIN_SI


@dataclass
class Gains:
    """The six-axis Cartesian gains applied at one tick (base frame, diagonal)."""

    stiffness_n_per_m: np.ndarray = field(default_factory=lambda: np.full(3, 2000.0))
    damping_ns_per_m: np.ndarray = field(default_factory=lambda: np.full(3, 90.0))
    rot_stiffness_nm_per_rad: np.ndarray = field(default_factory=lambda: np.full(3, 150.0))
    rot_damping_nms_per_rad: np.ndarray = field(default_factory=lambda: np.full(3, 17.0))


class ImpedanceController:
    """Computes joint torques for a Cartesian target and gains; holds the rate limiter's memory.

    Read-outs: ``fault_counts`` (faults per kind since ``reset``), ``nonfinite_events`` (ticks with a
    fault), ``last_fault`` (what the last fault was), ``reading_ok`` (the last ``compute`` ran the
    law), ``last_error``, ``last_twist``, ``last_lambda``.
    """

    def __init__(self, config: ControllerConfig | None = None, n_joints: int = 7) -> None:
        self.config = cfg = config or ControllerConfig()
        self.n = n = n_joints
        self.torque_limit = np.asarray(cfg.torque_limit_nm[:n_joints], dtype=np.float64)
        self._neg_torque_limit = -self.torque_limit
        self.q_nominal = np.zeros(n_joints)
        self._tau_prev = np.zeros(n_joints)
        self._wrench = np.zeros(6)
        self._verr = np.zeros(6)
        self._eye = np.eye(n_joints)
        self._reg6 = LAMBDA_REGULARISATION * np.eye(6)
        self._reg3 = LAMBDA_REGULARISATION * np.eye(3)
        self._hi = np.empty(n_joints)  # the limiter memory's window, per tick
        self._lo = np.empty(n_joints)
        self.fault_counts: dict[str, int] = dict.fromkeys(FAULT_KINDS, 0)
        self.nonfinite_events = 0
        self.last_fault = ""
        self._tick_faulted = False
        self.reading_ok = True
        self._dynamics_ok = True
        self._q_nominal_pending = False
        self.last_error = np.zeros(6)
        self.last_twist = np.zeros(6)
        self.last_lambda = np.eye(6)
        self._m_eff = np.ones(6)
        self._lambda_p = np.eye(3)
        self._minv_jt = np.zeros((n_joints, 6))
        self._mass_good = np.eye(n_joints)
        self._have_mass_good = False
        self._gravity_good = np.zeros(n_joints)
        self._bias_bound = cfg.max_bias_torque_factor * self.torque_limit
        self._max_mass_trace = n * cfg.max_joint_inertia_kg_m2
        # One buffer holds the whole reading and command, each entry as (x - centre) / half-range:
        # one |.| <= 1 test checks them all (NaN fails it too: max() propagates NaN, NaN <= 1 is
        # False), and for the gains (centre = half = max / 2) it also says "not negative".
        half_gain = 0.5 * cfg.max_gain_si
        rot = np.full(9, 1.0 + ROTATION_TOLERANCE)
        groups: list[tuple[str, np.ndarray, float]] = [
            ("q_rad", np.full(n, cfg.max_joint_angle_rad), 0.0),
            ("dq_rad_per_s", np.full(n, cfg.max_joint_speed_rad_per_s), 0.0),
            ("tcp_pos_base_m", np.full(3, cfg.max_reach_m), 0.0),
            ("tcp_rot_base", rot, 0.0),
            (
                "jac_base",
                np.r_[np.full(3 * n, cfg.max_reach_m), np.full(3 * n, 1.0 + ROTATION_TOLERANCE)],
                0.0,
            ),
            ("coriolis_nm", self._bias_bound, 0.0),
            ("gravity_nm", self._bias_bound, 0.0),
            ("target_pos_base_m", np.full(3, cfg.max_reach_m), 0.0),
            ("target_rot_base", rot, 0.0),
            ("gains", np.full(12, half_gain), half_gain),
        ]
        self._groups: list[tuple[str, slice]] = []
        start = 0
        for name, half, _ in groups:
            self._groups.append((name, slice(start, start + half.size)))
            start += half.size
        self._centre = np.concatenate([np.full(h.size, c) for _, h, c in groups])
        self._inv_half = 1.0 / np.concatenate([h for _, h, _ in groups])
        self._buf = np.empty(start)

    # --- faults ------------------------------------------------------------------------------

    def _fault(self, kind: str, detail: str) -> None:
        self.fault_counts[kind] += 1
        self.last_fault = f"{kind}: {detail}"
        if not self._tick_faulted:
            self._tick_faulted = True
            self.nonfinite_events += 1

    def _judge(self, name: str, values: np.ndarray, bound: np.ndarray | float, kind: str) -> bool:
        """Whether ``values`` are finite and within ``bound``; counts the fault where not."""
        if not np.all(np.isfinite(values)):
            self._fault(f"nonfinite_{kind}", f"{name} not finite")
            return False
        if not np.all(np.abs(values) <= bound):
            self._fault(f"absurd_{kind}", f"{name} beyond its bound ({np.max(np.abs(values)):.3g})")
            return False
        return True

    # --- episode ------------------------------------------------------------------------------

    def reset(self, state: RobotState, q_nominal: np.ndarray | None = None) -> None:
        """Start from the current state: posture target, rate limiter seeded with the hold torque.

        A bad coriolis or gravity reading is counted (``fault_counts``) and seeds zero; a bad
        posture target waits for the first good ``q``.
        """
        self.fault_counts = dict.fromkeys(FAULT_KINDS, 0)
        self.nonfinite_events = 0
        self.last_fault = ""
        self._tick_faulted = False
        self.reading_ok = True
        cfg = self.config
        q0 = np.array(state.q_rad if q_nominal is None else q_nominal, dtype=np.float64)
        self._q_nominal_pending = not self._judge("q_nominal", q0, cfg.max_joint_angle_rad, "input")
        self.q_nominal = np.zeros(self.n) if self._q_nominal_pending else q0
        g = np.array(state.gravity_nm, dtype=np.float64)
        if not self._judge("gravity_nm", g, self._bias_bound, "gravity"):
            g = np.zeros(self.n)
        self._gravity_good = g
        c = np.array(state.coriolis_nm, dtype=np.float64)
        if not self._judge("coriolis_nm", c, self._bias_bound, "input"):
            c = np.zeros(self.n)
        # seeded inside what can be output, as every later tick keeps it (no windup from the start)
        np.minimum(c, self.torque_limit - g, out=c)
        np.maximum(c, self._neg_torque_limit - g, out=c)
        self._tau_prev = c
        self._tick_faulted = False

    # --- per tick: dynamics -------------------------------------------------------------------

    def _in_range(self, lam: np.ndarray) -> bool:
        """The cheap conditioning check: diag(Lambda) within the effective-inertia bounds (NaN fails)."""
        d = lam.diagonal()
        return d.min() >= self.config.min_effective_inertia and d.max() <= self.config.max_effective_inertia

    def _solve(self, mass: np.ndarray, jac: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(M^-1 J^T, Lambda), or None where M and J give no usable Lambda: the conditioning check
        (diag(Lambda) in bounds, NaN fails it) and M's trace, which bounds its diagonal (a huge M,
        1e300 I, would pass the Lambda check at the regularisation's cap)."""
        try:
            minv_jt = np.linalg.solve(mass, jac.T)
            lam = np.linalg.inv(jac @ minv_jt + self._reg6)
        except np.linalg.LinAlgError:
            return None
        ok = self._in_range(lam) and mass.trace() <= self._max_mass_trace
        return (minv_jt, lam) if ok else None

    def _regularised_mass(self, mass: np.ndarray) -> np.ndarray:
        """A usable stand-in for an unusable M: its symmetric part with the eigenvalues raised to
        max / MAX_MASS_CONDITION, or unit inertia where it has nothing positive to keep."""
        unit = DEFAULT_JOINT_INERTIA_KG_M2 * self._eye
        if not np.all(np.isfinite(mass)) or float(np.abs(mass).max()) > self.config.max_joint_inertia_kg_m2:
            return unit
        try:
            w, v = np.linalg.eigh(0.5 * (mass + mass.T))
        except np.linalg.LinAlgError:
            return unit
        top = float(w.max())
        if not top > 0.0:
            return unit
        w = np.maximum(w, top / MAX_MASS_CONDITION)
        return (v * w) @ v.T

    def prepare(self, state: RobotState) -> np.ndarray:
        """Per-tick dynamics: Lambda = (J M^-1 J^T)^-1 and Jbar. Returns diag(Lambda) (6,) = M_eff.

        Call once per tick before ``compute`` (the adaptor needs M_eff to set the damping first).
        Never raises; the M_eff it returns is always finite and within the effective-inertia bounds
        (the last good one where this reading gives none). See the module docstring.
        """
        self._tick_faulted = False
        jac = state.jac_base
        mass = state.mass_matrix
        # A garbage M or J overflows in the products below: numpy's warning (an exception under
        # -W error) must not leave prepare; the checks that follow judge the result.
        with np.errstate(all="ignore"):
            got = self._solve(mass, jac)
            ok = got is not None
            if ok:
                minv_jt, lam = got
            else:
                lam = self._prepare_fallback(mass, jac)
                if lam is None:
                    self._dynamics_ok = False
                    return self._m_eff
        m_eff = lam.diagonal()  # what np.diag(lam) returned
        if ok:
            self._minv_jt = minv_jt
            np.copyto(self._mass_good, mass)
            self._have_mass_good = True
        self._dynamics_ok = True
        self.last_lambda = lam
        self._m_eff = m_eff
        return m_eff

    def _prepare_fallback(self, mass: np.ndarray, jac: np.ndarray) -> np.ndarray | None:
        """Slow path of ``prepare``: a bad J is left to ``compute`` (it counts the input fault); a
        bad M is counted here and replaced (module docstring). Returns Lambda or None."""
        cfg = self.config
        lin, ang = jac[:3], jac[3:]
        jac_ok = (
            bool(np.all(np.isfinite(jac)))
            and float(np.abs(lin).max()) <= cfg.max_reach_m
            and float(np.abs(ang).max()) <= 1.0 + ROTATION_TOLERANCE
        )
        if not jac_ok:
            return None
        self._fault("singular_mass", "the solve failed or diag(Lambda) is out of bounds")
        stand_ins = [self._mass_good] if self._have_mass_good else [self._regularised_mass(mass)]
        stand_ins.append(DEFAULT_JOINT_INERTIA_KG_M2 * self._eye)
        for stand_in in stand_ins:
            got = self._solve(stand_in, jac)
            if got is not None:
                self._minv_jt, lam = got
                return lam
        return None  # J is in bounds but gives no usable Lambda with any M

    def translational_inertia(self, state: RobotState) -> np.ndarray:
        """(J_p M^-1 J_p^T)^-1 (3, 3): the inertia a point contact meets with the wrist free to turn
        (not the position block of the 6x6 Lambda, which holds the rotation). After ``prepare``;
        the last good one where this tick's dynamics failed."""
        if not self._dynamics_ok:
            return self._lambda_p
        try:
            lam_p = np.linalg.inv(state.jac_base[:3] @ self._minv_jt[:, :3] + self._reg3)
        except np.linalg.LinAlgError:  # not reachable once prepare passed; kept as a guard
            return self._lambda_p
        self._lambda_p = lam_p
        return lam_p

    def effective_mass(self, state: RobotState) -> np.ndarray:
        """Diagonal of Lambda (6,), the M_eff for critical damping."""
        return self.prepare(state).copy()

    # --- per tick: the law --------------------------------------------------------------------

    def _check(
        self,
        state: RobotState,
        target_pos_base_m: np.ndarray,
        target_rot_base: np.ndarray,
        gains: Gains,
        target_twist: np.ndarray | None,
        extra_wrench_base: np.ndarray | None,
    ) -> np.ndarray | None:
        """The gravity to add this tick, or None where the tick must take the safe response."""
        buf = self._buf
        np.concatenate(
            (
                state.q_rad,
                state.dq_rad_per_s,
                state.tcp_pos_base_m,
                state.tcp_rot_base.reshape(-1),
                state.jac_base.reshape(-1),
                state.coriolis_nm,
                state.gravity_nm,
                target_pos_base_m,
                target_rot_base.reshape(-1),
                gains.stiffness_n_per_m,
                gains.damping_ns_per_m,
                gains.rot_stiffness_nm_per_rad,
                gains.rot_damping_nms_per_rad,
            ),
            out=buf,
        )
        np.subtract(buf, self._centre, out=buf)
        np.multiply(buf, self._inv_half, out=buf)
        np.abs(buf, out=buf)
        # |x| max, not a squared norm, for the optional inputs: 1e300 must fail, not overflow
        ok = buf.max() <= 1.0 and (
            target_twist is None
            or (
                float(np.abs(target_twist[:3]).max()) <= MAX_TARGET_SPEED_M_PER_S
                and float(np.abs(target_twist[3:]).max()) <= MAX_TARGET_ANGULAR_SPEED_RAD_PER_S
            )
        )
        if ok and extra_wrench_base is not None:
            ok = float(np.abs(extra_wrench_base).max()) <= MAX_EXTRA_WRENCH
        if ok:
            np.copyto(self._gravity_good, state.gravity_nm)
            return state.gravity_nm
        return self._diagnose(
            state, target_pos_base_m, target_rot_base, gains, target_twist, extra_wrench_base
        )

    def _diagnose(
        self,
        state: RobotState,
        target_pos_base_m: np.ndarray,
        target_rot_base: np.ndarray,
        gains: Gains,
        target_twist: np.ndarray | None,
        extra_wrench_base: np.ndarray | None,
    ) -> np.ndarray | None:
        """Slow path of ``_check``: count each failed input by kind; gravity alone keeps the law."""
        raw = {
            "q_rad": state.q_rad,
            "dq_rad_per_s": state.dq_rad_per_s,
            "tcp_pos_base_m": state.tcp_pos_base_m,
            "tcp_rot_base": state.tcp_rot_base,
            "jac_base": state.jac_base,
            "coriolis_nm": state.coriolis_nm,
            "gravity_nm": state.gravity_nm,
            "target_pos_base_m": target_pos_base_m,
            "target_rot_base": target_rot_base,
            "gains": np.concatenate([np.ravel(x) for x in vars(gains).values()]),
        }
        gravity: np.ndarray | None = state.gravity_nm
        law_ok = True
        for name, sl in self._groups:
            if self._buf[sl].max() <= 1.0:
                continue
            if name == "gravity_nm":
                gravity = self._gravity_good
                kind = "gravity"
            else:
                law_ok = False
                kind = "input"
            self._fault(("absurd_" if np.all(np.isfinite(raw[name])) else "nonfinite_") + kind, name)
        optional: list[tuple[str, np.ndarray, float]] = []
        if target_twist is not None:
            optional.append(("target_twist[:3]", target_twist[:3], MAX_TARGET_SPEED_M_PER_S))
            optional.append(("target_twist[3:]", target_twist[3:], MAX_TARGET_ANGULAR_SPEED_RAD_PER_S))
        if extra_wrench_base is not None:
            optional.append(("extra_wrench_base", extra_wrench_base, MAX_EXTRA_WRENCH))
        for name, x, bound in optional:
            if law_ok and not self._judge(name, x, bound, "input"):
                law_ok = False
        if gravity is state.gravity_nm:  # this reading's gravity is good: the safe response uses it
            np.copyto(self._gravity_good, gravity)
        return gravity if law_ok else None

    def _safe_output(self) -> np.ndarray:
        """The fault response: the own torque one rate-limit step toward zero, last good gravity."""
        self.reading_ok = False
        self.last_twist = np.zeros(6)  # nothing was measured: the adaptor's tank refills nothing
        rl = self.config.torque_rate_limit_nm_per_tick
        step = np.minimum(self._tau_prev, rl)
        np.maximum(step, -rl, out=step)
        return self._limit_and_output(self._tau_prev - step, self._gravity_good)

    def _limit_and_output(self, tau: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Keep the limiter's memory ``tau`` inside what can be output, then saturate tau + g.

        np.minimum / np.maximum give np.clip's values bit for bit, at a fraction of its overhead.
        """
        np.subtract(self.torque_limit, g, out=self._hi)
        np.subtract(self._neg_torque_limit, g, out=self._lo)
        np.minimum(tau, self._hi, out=tau)
        np.maximum(tau, self._lo, out=tau)
        self._tau_prev = tau
        self._tick_faulted = False
        out = tau + g
        np.minimum(out, self.torque_limit, out=out)
        return np.maximum(out, self._neg_torque_limit, out=out)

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
        Never raises; the result is finite and within ``torque_limit`` (the module docstring says
        what a tick with a fault outputs).
        """
        g = self._check(state, target_pos_base_m, target_rot_base, gains, target_twist, extra_wrench_base)
        if g is None or not self._dynamics_ok:
            return self._safe_output()
        self.reading_ok = True
        if self._q_nominal_pending:  # reset saw no usable posture: the first good q is the target
            self.q_nominal = np.array(state.q_rad, dtype=np.float64)
            self._q_nominal_pending = False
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
        dq_ns = state.dq_rad_per_s - jbar @ twist if cfg.nullspace_damp_null_velocity else state.dq_rad_per_s
        tau_ns_raw = (
            cfg.nullspace_stiffness_nm_per_rad * (self.q_nominal - state.q_rad)
            - cfg.nullspace_damping_nms_per_rad * dq_ns
        )
        tau_ns = tau_ns_raw - jac.T @ (jbar.T @ tau_ns_raw)

        tau = tau_task + tau_ns + state.coriolis_nm
        if not math.isfinite(float(tau @ tau)):  # backstop: in-bound inputs cannot get here
            self._fault("nonfinite_torque", "the law's output")
            return self._safe_output()
        # Rate limit the controller's own torque (gravity is added after, as franka_ros does).
        rl = cfg.torque_rate_limit_nm_per_tick
        step = tau - self._tau_prev
        np.minimum(step, rl, out=step)
        np.maximum(step, -rl, out=step)
        return self._limit_and_output(self._tau_prev + step, g)
