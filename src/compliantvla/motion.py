"""The motion the compliance rides on: an equilibrium target that integrates the VLA's deltas.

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
- **A ramp with feed-forward velocity.** Within the env step the tick target moves from where it is
  toward the goal at the row's own speed (``|goal - target| / step period``), and the damper acts
  on the velocity error ``v_d - v``, so it does not fight commanded motion.
- **A force budget in contact.** Once contact is established (the low-passed wrist force above
  ``onset_force_n``, held for ``contact_hold_s``), the lead on each axis is clipped to
  ``contact_force_budget_n / K_i``: the spring can never press harder than the budget, whatever the
  policy commands, and this acts at the tick, before any coach reply.
- **An impact-aware approach.** While no contact is established and the arm may be about to touch
  something (``guarded``: the coach says Approaching, or it is silent, or the policy's commanded
  speed is slow, as a VLA's is near objects), the target's speed is bounded so a first touch stays
  under ``touch_force_n``: ISO/TS 15066's transient-contact model ``F_peak = v sqrt(k_c m_eff)``
  gives ``v_max = F / sqrt(k_c m_eff)`` with m_eff = u^T Lambda u along the motion direction u and
  k_c the contact stiffness of the backend (``TaskSpec.contact_stiffness_n_per_m``).

Orientation follows the same integration and ramp, with the lead clipped to ``lead_rot_rad``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from compliantvla.controller import orientation_error, rotvec_to_mat


@dataclass(frozen=True)
class MotionConfig:
    """Knobs of the equilibrium target, with units. ``enabled=False`` is the landed behaviour
    (target = measured pose + row, no ramp, no feed-forward, no bounds)."""

    enabled: bool = True
    lead_free_m: float = 0.02  # largest |goal - x| per axis without contact
    lead_rot_rad: float = 0.1  # largest rotation between the orientation goal and the TCP
    contact_force_budget_n: float = 20.0  # K_i |lead_i| <= budget once contact is established
    onset_force_n: float = 5.0  # low-passed |F| that establishes contact (at the tick)
    contact_hold_s: float = 0.5  # contact stays established this long after the force drops
    touch_force_n: float = 20.0  # the first-touch peak the approach bound aims at
    slow_command_m_per_s: float = 0.15  # commanded speeds below this are "approaching"
    approach_guard: bool = False  # off by default: measured, it times R1 out (docs/RESULTS.md)
    min_speed_m_per_s: float = 0.005  # the approach bound never goes below this
    guard_lead_floor_m: float = 0.001  # the guarded lead bound (bound D / K) plus this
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
        self.speed_bound_m_per_s = math.inf
        self.guarded = False
        self.in_contact = False
        self._last_contact_s = -math.inf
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
        self.speed_bound_m_per_s = math.inf
        self.guarded = False
        self.in_contact = False
        self._last_contact_s = -math.inf
        self.lead_bound_m[:] = self.config.lead_free_m

    # --- env-step rate ---------------------------------------------------------------------

    def set_row(
        self,
        pos_m: np.ndarray,
        rot: np.ndarray,
        delta_pos_m: np.ndarray,
        delta_rotvec_rad: np.ndarray,
        guarded: bool,
    ) -> None:
        """A new row: move the goal by the row's delta, clip its lead, start the ramp toward it.

        ``guarded``: the caller's judgement that the arm may be about to touch something (coach
        phase, coach silence); a slow commanded speed adds to it here.
        """
        cfg = self.config
        commanded_speed = float(np.linalg.norm(delta_pos_m)) / self.step_period_s
        self.guarded = cfg.approach_guard and (guarded or 1e-3 < commanded_speed < cfg.slow_command_m_per_s)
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
        self,
        time_s: float,
        pos_m: np.ndarray,
        rot: np.ndarray,
        force_lp_n: np.ndarray,
        stiffness_n_per_m: np.ndarray,
        damping_ns_per_m: np.ndarray,
        lambda_pos: np.ndarray,
        contact_stiffness_n_per_m: float,
    ) -> None:
        """Advance the tick target by one period; update contact, the lead and speed bounds."""
        cfg = self.config
        dt = self.period_s
        f_lp = math.sqrt(float(force_lp_n @ force_lp_n))
        if f_lp > cfg.onset_force_n:
            self._last_contact_s = time_s
        self.in_contact = time_s - self._last_contact_s <= cfg.contact_hold_s
        if self.in_contact:
            np.minimum(
                cfg.lead_free_m,
                cfg.contact_force_budget_n / np.maximum(stiffness_n_per_m, 1e-6),
                out=self.lead_bound_m,
            )
        else:
            self.lead_bound_m[:] = cfg.lead_free_m

        v = self._ramp_vel
        speed = math.sqrt(float(v @ v))
        bound = math.inf
        if self.guarded and not self.in_contact and speed > 0.0:
            m_dir = directional_mass_kg(lambda_pos, v)
            bound = max(
                cfg.min_speed_m_per_s,
                touch_speed_limit_m_per_s(cfg.touch_force_n, contact_stiffness_n_per_m, m_dir),
            )
        self.speed_bound_m_per_s = bound
        if bound < math.inf:
            # The spring alone drives the arm at about K e / D: a lead above bound D / K would push
            # it past the bound however slowly the target itself moves.
            np.minimum(
                self.lead_bound_m,
                bound * damping_ns_per_m / np.maximum(stiffness_n_per_m, 1e-6) + cfg.guard_lead_floor_m,
                out=self.lead_bound_m,
            )
        scale = 1.0 if speed <= bound else bound / speed
        step = v * (scale * dt)
        remaining = self.goal_pos_m - self.pos_m
        # stop at the goal, per axis (the ramp never overshoots it)
        step = np.where(np.abs(step) > np.abs(remaining), remaining, step)
        self.pos_m += step
        lo, hi = pos_m - self.lead_bound_m, pos_m + self.lead_bound_m
        clipped = (self.pos_m < lo) | (self.pos_m > hi)
        np.clip(self.pos_m, lo, hi, out=self.pos_m)
        np.clip(self.goal_pos_m, lo, hi, out=self.goal_pos_m)
        # feed-forward only for the ramp's own motion: a target dragged by the lead clip is not
        # commanded motion (feeding its velocity forward would cancel the damping of an overshoot)
        # In contact none at all: D v_d would press beyond the force budget on a blocked axis.
        if self.in_contact:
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
        self.ang_vel_rad_per_s[:] = 0.0 if self.in_contact else w / dt
        lead = orientation_error(self.rot, rot)
        ang = math.sqrt(float(lead @ lead))
        if ang > cfg.lead_rot_rad:
            self.rot[:] = rotvec_to_mat(lead * (cfg.lead_rot_rad / ang)) @ rot
            self.ang_vel_rad_per_s[:] = 0.0
