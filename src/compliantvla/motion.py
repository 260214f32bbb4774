"""The motion the compliance rides on: an equilibrium target and an impact-aware approach.

Both are opt-in (``AdaptorConfig.motion``, ``AdaptorConfig.approach``; ``--motion-target``,
``--approach-limit``): measured in docs/RESULTS.md, where they help and where they do not.

A VLA's rows are displacements relative to the current TCP pose, made for a stiff tracker (OSC,
``pd_ee_delta_pose``) that covers most of a row within one env step. A compliant arm covers less,
and a target re-based on the measured pose every step then makes the spring force at most K times
one row: the arm lags, and a pusher never builds the force a heavy object needs. This module keeps
an equilibrium target instead (pure numpy, no simulator, nothing that allocates per tick except
small temporaries):

- **Integration with a bounded lead.** At each env step the goal moves by the row's delta from
  where the previous goal was (``goal + delta``), not from the measured pose; the goal's distance
  from the measured pose (the lead) is clipped per axis, so a lagging arm still arrives and a
  blocked one is never pulled harder than the lead allows. serl clips the same error at 1 cm.
- **A ramp** (and optionally feed-forward velocity). Within the env step the tick target moves from
  where it is toward the goal at the row's own speed (``|goal - target| / step period``); with
  ``feedforward`` the damper acts on the velocity error ``v_d - v``.
- **A force budget in contact.** While in contact (the adaptor's: the low-passed wrist force above
  ``AdaptorConfig.contact_onset_force_n``, held for ``contact_hold_s``), the lead on each axis is clipped to
  ``contact_force_budget_n / K_i``: the spring can never press harder than the budget, whatever the
  policy commands, and this acts at the tick, before any coach reply.
- **An impact-aware approach** (``ApproachLimiter``, independent of the target). A first touch
  peaks at ISO/TS 15066's transient-contact ``F_peak = v sqrt(k_c m)``: with m = u^T Lambda_p u
  along the approach direction u and k_c the backend's contact stiffness
  (``TaskSpec.contact_stiffness_n_per_m``, measured with ``scripts/first_touch.py``), a touch stays
  under ``touch_force_n`` below ``v_max = F / sqrt(k_c m)``. The limiter brakes the TCP's speed
  along u down to v_max with a damper of time constant ``braking_time_s``, wherever a touch is
  expected: just after a contact while the hand is off the surface again (u = into the last
  contact; a wiping pad or a pusher that bounces comes back slowly) and, before any contact, while
  the arm may be about to touch something (u = the commanded motion; the coach says Approaching or
  is silent, or the policy's commanded speed is slow, as a VLA's is near objects). While the hand
  touches, nothing is braked: no impact can happen where contact already is.

Orientation follows the same ramp, re-based on the measured orientation at each row (integrated
only with ``integrate_rotation``), with the lead clipped to ``lead_rot_rad``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from compliantvla.formats import APPROACH_GATES, check_choice
from compliantvla.rotations import orientation_error, rotvec_to_mat


@dataclass(frozen=True)
class MotionConfig:
    """Knobs of the equilibrium target, with units. Disabled by default: the target is then
    "measured pose + row" per env step (the OSC convention)."""

    enabled: bool = False
    lead_free_m: float = 0.02  # largest |goal - x| per axis without contact
    lead_rot_rad: float = 0.1  # largest rotation between the orientation goal and the TCP
    contact_force_budget_n: float = 20.0  # K_i |lead_i| <= budget while in contact
    # Rotations re-based on the measured orientation (the landed semantics) unless True: the stand-ins
    # command a chunk's rotation as one repeated P-correction of the current error, which an
    # integrated goal would count once per row (measured: oscillation on ManiSkill T1).
    integrate_rotation: bool = False
    feedforward: bool = False  # damp v - v_d, not v; off by default: measured, higher peaks on R1/R2


def touch_speed_limit_m_per_s(
    touch_force_n: float, contact_stiffness_n_per_m: float, mass_kg: float
) -> float:
    """ISO/TS 15066 transient contact: the speed whose impact peaks at ``touch_force_n``.

    F_peak = v sqrt(k m)  =>  v = F / sqrt(k m). Non-positive or non-finite inputs give +inf (no bound).
    """
    km = contact_stiffness_n_per_m * mass_kg
    if not (km > 0.0 and math.isfinite(km)):
        return math.inf
    return touch_force_n / math.sqrt(km)


def directional_mass_kg(lambda_pos: np.ndarray, direction: np.ndarray) -> float:
    """u^T Lambda u for the unit vector along ``direction`` (the mass a contact along it meets)."""
    n = float(np.linalg.norm(direction))
    if n < 1e-12:
        return float(np.max(np.diag(lambda_pos)))
    u = direction / n
    return float(u @ lambda_pos @ u)


class EquilibriumTarget:
    """Goal (env-step rate) and tick target (physics rate) of the adaptor. See the module docstring."""

    def __init__(self, config: MotionConfig, step_period_s: float, period_s: float) -> None:
        self.config = config
        self.step_period_s = step_period_s
        self.period_s = period_s
        self.goal_pos_m = np.zeros(3)
        self.goal_rot = np.eye(3)
        self.pos_m = np.zeros(3)  # the tick target
        self.rot = np.eye(3)
        self.vel_m_per_s = np.zeros(3)  # the tick target's velocity (feed-forward)
        self.ang_vel_rad_per_s = np.zeros(3)
        self._ramp_vel = np.zeros(3)
        self._ramp_ang_vel = np.zeros(3)
        self.lead_bound_m = np.full(3, config.lead_free_m)

    def reset(self, pos_m: np.ndarray, rot: np.ndarray) -> None:
        self.goal_pos_m[:] = pos_m
        self.goal_rot[:] = rot
        self.pos_m[:] = pos_m
        self.rot[:] = rot
        self.vel_m_per_s[:] = 0.0
        self.ang_vel_rad_per_s[:] = 0.0
        self._ramp_vel[:] = 0.0
        self._ramp_ang_vel[:] = 0.0
        self.lead_bound_m[:] = self.config.lead_free_m

    # --- env-step rate ---------------------------------------------------------------------

    def set_row(
        self, pos_m: np.ndarray, rot: np.ndarray, delta_pos_m: np.ndarray, delta_rotvec_rad: np.ndarray
    ) -> None:
        """A new row: move the goal by the row's delta, clip its lead, start the ramp toward it."""
        cfg = self.config
        self.goal_pos_m += delta_pos_m
        np.clip(self.goal_pos_m, pos_m - self.lead_bound_m, pos_m + self.lead_bound_m, out=self.goal_pos_m)
        base_rot = self.goal_rot if cfg.integrate_rotation else rot
        self.goal_rot[:] = rotvec_to_mat(delta_rotvec_rad) @ base_rot
        lead_rot = orientation_error(self.goal_rot, rot)
        ang = float(np.linalg.norm(lead_rot))
        if ang > cfg.lead_rot_rad:
            self.goal_rot[:] = rotvec_to_mat(lead_rot * (cfg.lead_rot_rad / ang)) @ rot
        self._ramp_vel[:] = (self.goal_pos_m - self.pos_m) / self.step_period_s
        self._ramp_ang_vel[:] = orientation_error(self.goal_rot, self.rot) / self.step_period_s

    # --- physics rate ----------------------------------------------------------------------

    def tick(
        self, pos_m: np.ndarray, rot: np.ndarray, in_contact: bool, stiffness_n_per_m: np.ndarray
    ) -> None:
        """Advance the tick target by one period; ``in_contact`` clips the lead to the force budget."""
        cfg = self.config
        dt = self.period_s
        if in_contact:
            np.minimum(
                cfg.lead_free_m,
                cfg.contact_force_budget_n / np.maximum(stiffness_n_per_m, 1e-6),
                out=self.lead_bound_m,
            )
        else:
            self.lead_bound_m[:] = cfg.lead_free_m
        step = self._ramp_vel * dt
        remaining = self.goal_pos_m - self.pos_m
        # stop at the goal, per axis (the ramp never overshoots it)
        step = np.where(np.abs(step) > np.abs(remaining), remaining, step)
        self.pos_m += step
        lo, hi = pos_m - self.lead_bound_m, pos_m + self.lead_bound_m
        clipped = (self.pos_m < lo) | (self.pos_m > hi)
        np.clip(self.pos_m, lo, hi, out=self.pos_m)
        np.clip(self.goal_pos_m, lo, hi, out=self.goal_pos_m)
        # Feed-forward only for the ramp's own motion (a target dragged by the lead clip is not
        # commanded motion: its velocity would cancel the damping of an overshoot), and none in
        # contact (D v_d would press beyond the force budget on a blocked axis).
        if in_contact:
            self.vel_m_per_s[:] = 0.0
        else:
            self.vel_m_per_s[:] = np.where(clipped, 0.0, step / dt)

        # orientation: ramp toward the goal, never past it, lead clipped
        rem = orientation_error(self.goal_rot, self.rot)
        w_step = self._ramp_ang_vel * dt
        rem_n = math.sqrt(float(rem @ rem))
        stp_n = math.sqrt(float(w_step @ w_step))
        w = rem if stp_n >= rem_n else w_step
        self.rot[:] = rotvec_to_mat(w) @ self.rot
        self.ang_vel_rad_per_s[:] = 0.0 if in_contact else w / dt
        lead = orientation_error(self.rot, rot)
        ang = math.sqrt(float(lead @ lead))
        if ang > cfg.lead_rot_rad:
            self.rot[:] = rotvec_to_mat(lead * (cfg.lead_rot_rad / ang)) @ rot
            self.ang_vel_rad_per_s[:] = 0.0


@dataclass(frozen=True)
class ApproachConfig:
    """Knobs of the impact-aware approach (``ApproachLimiter``), with units.

    ``gate`` says where a touch is expected:

    - ``"proximity"``: where a proximity reading (``set_proximity``: the gap to the next surface
      along the TCP's motion, from a wrist depth/ToF sensor; ``envs/proximity.py`` in MuJoCo) is
      short: the speed along the motion is bounded by a braking profile
      ``v <= sqrt(v_touch^2 + 2 a gap)`` that reaches the ISO/TS 15066 touch speed at the surface;
    - ``"command"``: where the coach says Approaching or is silent, or the commanded rows are slow
      (measured on R1/R2 tuning seeds 0-9: the gated limiter changed the episodes tripping the
      1 kHz verdict by -2 to +2 of 10; docs/RESULTS.md, "First touches").

    With ``"command"``, a hand that left a contact within ``AdaptorConfig.contact_hold_s`` is
    braked to the touch speed along the direction into it (with ``"proximity"`` the sensor sees
    the surface it left). While the hand touches, nothing is braked.
    """

    enabled: bool = False
    gate: str = "command"  # "command" or "proximity" (APPROACH_GATES)
    touch_force_n: float = 15.0  # the first-touch peak the speed bound aims at
    slow_command_m_per_s: float = 0.15  # commanded speeds below this are "approaching"
    braking_time_s: float = 0.003  # the brake's damper: D = m_eff / braking_time_s
    min_speed_m_per_s: float = 0.01  # the bound never goes below this
    axis_share: float = 0.2  # an axis is braked where the commanded direction has this share of it
    braking_decel_m_per_s2: float = 0.5  # the proximity profile's deceleration a
    proximity_margin_m: float = 0.003  # the profile reaches the touch speed this far out
    # a gap this short for this long is a contact, not an approach: a light object pushed, a held
    # one sliding on a shelf (their force stays under the onset, so only the gap says so)
    surface_gap_m: float = 0.0015
    surface_settle_s: float = 0.05
    proximity_period_s: float = 0.01  # how often the gap is read (a wrist depth camera: 90 Hz)
    min_sense_speed_m_per_s: float = 0.005  # below this speed there is no direction to look along

    def __post_init__(self) -> None:
        check_choice("ApproachConfig.gate", self.gate, APPROACH_GATES)
        if self.braking_decel_m_per_s2 <= 0 or self.proximity_period_s <= 0:
            raise ValueError("braking_decel_m_per_s2 and proximity_period_s must be positive")


class ApproachLimiter:
    """Brakes the TCP along the direction a touch is expected to the ISO/TS 15066 touch speed.

    ``set_row`` (env-step rate) says whether the arm may be about to touch something and along
    which directions; ``tick`` (physics rate) returns the braking force [N] (base frame) to add to
    the Cartesian wrench, zero while the hand touches or nothing is expected.
    """

    def __init__(self, config: ApproachConfig) -> None:
        self.config = config
        self.speed_bound_m_per_s = math.inf
        self.brake_n = np.zeros(3)
        # unit directions braked while guarded: per Cartesian axis of the commanded motion (a row
        # along x and down may touch in z, where the z speed, not the speed along the row, makes
        # the impact); fixed for the row, so chosen at the env step, not in the tick
        self._approach_dirs: list[np.ndarray] = []
        self._contact_dir = np.zeros(3)  # unit vector into the last contact
        self.guarded = False
        # the last proximity readings: gaps [m] along unit directions, and when they were read
        self.gap_m = math.inf  # the shortest (for the trace)
        self._gaps = np.full(4, math.inf)
        self._gap_dirs = np.zeros((4, 3))
        self._sense_dirs = np.zeros((4, 3))
        self._n_gaps = 0
        self._gap_time_s = -math.inf
        self._next_sense_s = 0.0
        self._surface_since_s = math.inf  # since when the gap has been a contact's
        self._any_gap = False  # a reading in range (else the proximity gate has nothing to brake)
        # where a surface is near (proximity gate): the unit direction toward it, else None; the
        # adaptor then bounds the spring's push along it to the touch force
        self.guard_dir: np.ndarray | None = None

    def reset(self) -> None:
        self.speed_bound_m_per_s = math.inf
        self.brake_n[:] = 0.0
        self._approach_dirs = []
        self._contact_dir[:] = 0.0
        self.guarded = False
        self.gap_m = math.inf
        self._gaps[:] = math.inf
        self._n_gaps = 0
        self._gap_time_s = -math.inf
        self._next_sense_s = 0.0
        self._surface_since_s = math.inf
        self._any_gap = False
        self.guard_dir = None

    def proximity_directions(self, velocity_m_per_s: np.ndarray, time_s: float) -> np.ndarray | None:
        """The unit directions (k, 3) to read the gap along now, or None if no reading is due.

        The TCP's direction of motion and each Cartesian axis it moves along (a stroke along a
        board that sinks toward it meets the board along z, not along the stroke). Called by
        whoever owns the sensor, at any rate; readings are asked for every ``proximity_period_s``.
        """
        cfg = self.config
        if not (cfg.enabled and cfg.gate == "proximity") or time_s < self._next_sense_s - 1e-9:
            return None
        self._next_sense_s = time_s + cfg.proximity_period_s
        speed = math.sqrt(float(velocity_m_per_s @ velocity_m_per_s))
        self._n_gaps = 0
        self._any_gap = False
        if speed < cfg.min_sense_speed_m_per_s:
            return None
        dirs = self._sense_dirs
        np.divide(velocity_m_per_s, speed, out=dirs[0])
        k = 1
        for i in range(3):
            if abs(velocity_m_per_s[i]) > cfg.min_sense_speed_m_per_s and abs(dirs[0, i]) < 0.999:
                dirs[k] = 0.0
                dirs[k, i] = 1.0 if velocity_m_per_s[i] > 0 else -1.0
                k += 1
        return dirs[:k]

    def set_proximity(self, gaps_m: np.ndarray, directions: np.ndarray, time_s: float) -> None:
        """Proximity readings: ``gaps_m`` (k,) [m] to the next surface along the unit ``directions``
        (k, 3); a non-finite or negative gap means nothing in range."""
        k = min(len(gaps_m), len(self._gaps))
        for i in range(k):
            g = float(gaps_m[i])
            self._gaps[i] = g if math.isfinite(g) and g >= 0.0 else math.inf
        self._gap_dirs[:k] = directions[:k]
        self._n_gaps = k
        self._gap_time_s = time_s
        self.gap_m = float(self._gaps[:k].min()) if k else math.inf
        self._any_gap = math.isfinite(self.gap_m)
        if self.gap_m > self.config.surface_gap_m:
            self._surface_since_s = math.inf
        elif not math.isfinite(self._surface_since_s):
            self._surface_since_s = time_s

    def set_row(self, commanded_motion_m: np.ndarray, step_period_s: float, guarded: bool) -> None:
        """``guarded``: the caller's judgement (coach phase Approaching, coach silent); a slow
        commanded speed adds to it here."""
        cfg = self.config
        n = float(np.linalg.norm(commanded_motion_m))
        self.guarded = (
            cfg.enabled
            and cfg.gate == "command"  # the proximity gate reads the sensor, not the command
            and n > 1e-6
            and (guarded or n / step_period_s < cfg.slow_command_m_per_s)
        )
        share = commanded_motion_m / n if self.guarded else np.zeros(3)
        self._approach_dirs = [
            np.sign(share[i]) * _AXES[i] for i in range(3) if abs(share[i]) > cfg.axis_share
        ]

    def could_brake(self, touching: bool, in_contact: bool, time_s: float) -> bool:
        """Whether ``tick`` may brake now; when not, it needs no inertia (the caller may skip
        computing Lambda_p)."""
        cfg = self.config
        if not cfg.enabled or touching:
            return False
        if cfg.gate == "proximity":  # the sensor sees a surface just left too
            return self._any_gap and time_s - self._surface_since_s < cfg.surface_settle_s
        if in_contact:
            return bool(self._contact_dir.any())
        return self.guarded and bool(self._approach_dirs)

    def tick(
        self,
        velocity_m_per_s: np.ndarray,
        force_lp_n: np.ndarray,
        touching: bool,
        in_contact: bool,
        lambda_pos: np.ndarray | None,
        contact_stiffness_n_per_m: float,
        time_s: float = 0.0,
    ) -> np.ndarray:
        """The braking force for this tick. ``touching``: the force is above the onset now;
        ``in_contact``: a contact within the hold time (the hand may be off the surface again);
        ``lambda_pos``: (J_p M^-1 J_p^T)^-1, read only where ``could_brake``."""
        cfg = self.config
        self.brake_n[:] = 0.0
        self.speed_bound_m_per_s = math.inf
        self.guard_dir = None
        if cfg.enabled and touching:
            f = math.sqrt(float(force_lp_n @ force_lp_n))
            self._contact_dir[:] = -force_lp_n / f  # the surface pushes the hand out of it
        if not self.could_brake(touching, in_contact, time_s):
            return self.brake_n
        assert lambda_pos is not None
        if cfg.gate == "proximity":
            elapsed = max(time_s - self._gap_time_s, 0.0)
            for i in range(self._n_gaps):
                if not math.isfinite(self._gaps[i]):
                    continue
                u = self._gap_dirs[i]
                v_u = float(velocity_m_per_s @ u)
                if v_u <= 0.0:
                    continue
                # the gap now: the reading minus what the TCP travelled since (the sensor runs slower)
                gap = max(self._gaps[i] - v_u * elapsed, 0.0)
                room = max(gap - cfg.proximity_margin_m, 0.0)
                self._brake_toward(u, v_u, lambda_pos, contact_stiffness_n_per_m, room, True)
            return self.brake_n
        dirs = [self._contact_dir] if in_contact else self._approach_dirs
        for u in dirs:
            self._brake_toward(
                u, float(velocity_m_per_s @ u), lambda_pos, contact_stiffness_n_per_m, 0.0, False
            )
        return self.brake_n

    def _brake_toward(
        self,
        u: np.ndarray,
        v_u: float,
        lambda_pos: np.ndarray,
        contact_stiffness: float,
        room_m: float,
        guard: bool,
    ) -> None:
        """Add the brake along unit ``u`` for a speed ``v_u`` toward a touch ``room_m`` away: the
        bound is sqrt(v_touch^2 + 2 a room), v_touch = F / sqrt(k m) (ISO/TS 15066) at m = u^T
        Lambda_p u; ``guard``: the tightest such direction becomes ``guard_dir``."""
        cfg = self.config
        m = directional_mass_kg(lambda_pos, u)
        v_touch = max(
            cfg.min_speed_m_per_s, touch_speed_limit_m_per_s(cfg.touch_force_n, contact_stiffness, m)
        )
        bound = v_touch
        if room_m > 0.0:
            bound = math.sqrt(v_touch * v_touch + 2.0 * cfg.braking_decel_m_per_s2 * room_m)
        if bound < self.speed_bound_m_per_s:
            self.speed_bound_m_per_s = bound
            if guard:
                self.guard_dir = u
        if v_u > bound:
            self.brake_n -= (m / cfg.braking_time_s) * (v_u - bound) * u

    def cap_target(
        self, target_m: np.ndarray, pos_m: np.ndarray, stiffness_n_per_m: np.ndarray, out: np.ndarray
    ) -> np.ndarray:
        """``target_m``, moved back so the spring (diagonal K) pushes toward ``guard_dir`` with at
        most the touch force: near a surface the brake then only has the arm's momentum to take,
        not the lead a blocked VLA keeps adding. ``target_m`` itself when nothing is guarded."""
        u = self.guard_dir
        if u is None:
            return target_m
        e_u = float((target_m - pos_m) @ u)
        k_u = float(u @ (stiffness_n_per_m * u))
        cap = self.config.touch_force_n / max(k_u, 1e-6)
        if e_u <= cap:
            return target_m
        return np.subtract(target_m, (e_u - cap) * u, out=out)


_AXES = np.eye(3)
