"""The embedded offline coach: contact phase and anisotropic stiffness from rules, no network.

Phase (from the wrench, EE velocity, gripper state and the commanded motion):

- ``Contact``: the motion is blocked (commanded > 2 cm/s, measured EE speed < 20 % of it, the
  wrench now > ``touch_n``), or |F| >= ``contact_n`` (3 N), judged on the larger of the
  instantaneous wrench and the peak since the last query; or a contact within ``contact_hold_s``
  (1 s) while the commanded motion does not lead away from it (a wiping stroke skipping over the
  surface stays in Contact).
- A closed gripper with a light, straight-down force (< ``payload_max_n``) is carrying a payload:
  its weight is not contact.
- ``Retreat``: no contact now, a contact within the last ``retreat_window_s`` and the commanded
  motion points away from it (along the last contact force, which pushes the hand out of the
  surface), or upward.
- ``Approaching``: no contact, but a light force (> ``touch_n``), or the commanded motion is slow
  (< ``approach_speed_m_per_s``, 15 cm/s: policies slow down near objects).
- ``Free_motion``: otherwise.

Stiffness (the paper's hierarchy inside the task's impedance range [k_min, k_max]): Free_motion at
``phase_fraction["Free_motion"]`` of the range (1.0), Approaching and Retreat at 0.6; in Contact the
contact-normal axis (largest |F| component) goes to the range minimum and the tangential axes stay
at the Approaching level (with our policies' targets relative to the current pose, a soft tangential
axis cannot follow a wiping stroke against friction: measured, R2 timed out at 75 % cleaned with all
axes at 0.2). Motion-axis rule: along the primary commanded motion axis K is scaled by
``motion_axis_scale`` (0.85), the constraint axes by ``constraint_axis_scale`` (1.2). Where the
task's ``motion_axis_role`` (``CoachInput.extra``) is "transmit" (the horizontal motion itself
pushes, e.g. a heavy box), a horizontal primary axis keeps its stiffness and in Contact goes to the
range maximum; the other axes keep their level (a soft vertical axis lets the pusher ride up the
face it pushes: measured 1-2 cm at 800 N/m) and alpha_force bounds every axis's force. The primary
axis has hysteresis (another axis must exceed it by ``primary_switch_ratio``) so advice does not
flip between axes with equal commanded motion. D = ``damping_ratio`` (15 %) of K (the paper's 10-20
%; the controller itself uses critical damping from Lambda).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from compliantvla.coach.base import Advice, CoachInput, Phase

DEFAULT_PHASE_FRACTION = {
    Phase.FREE_MOTION: 1.0,
    Phase.APPROACHING: 0.6,
    Phase.RETREAT: 0.6,
    Phase.CONTACT: 0.2,
}


@dataclass
class RuleCoach:
    """Offline coach (``--coach offline``). Deterministic given its inputs and its short memory."""

    contact_n: float = 3.0
    touch_n: float = 1.0
    approach_speed_m_per_s: float = 0.15
    retreat_window_s: float = 2.0
    contact_hold_s: float = 1.0
    primary_switch_ratio: float = 1.5
    payload_max_n: float = 10.0
    motion_axis_scale: float = 0.85
    constraint_axis_scale: float = 1.2
    damping_ratio: float = 0.15
    env_step_s: float = 0.05
    phase_fraction: dict[Phase, float] = field(default_factory=lambda: dict(DEFAULT_PHASE_FRACTION))
    name: str = "offline-rules-v1"
    needs_images: bool = False
    deterministic: bool = True  # instant and in-process: eval may run it in lockstep
    _last_contact_time_s: float | None = None
    _last_contact_dir: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _primary: int | None = None

    def reset(self) -> None:
        self._last_contact_time_s = None
        self._last_contact_dir = np.zeros(3)
        self._primary = None

    def force_evidence(self, inp: CoachInput) -> np.ndarray:
        """The force to judge contact by: the instantaneous wrench or, if larger, the peak since the
        last query (``extra["force_peak_n"]``, kept by the adaptor at every tick), so a chattering
        contact is not missed by a 2 Hz sample."""
        f = np.nan_to_num(np.asarray(inp.wrench_base_n[:3], dtype=float), nan=0.0)
        peak = inp.extra.get("force_peak_n")
        if peak is not None:
            p = np.nan_to_num(np.asarray(peak, dtype=float)[:3], nan=0.0)
            if np.linalg.norm(p) > np.linalg.norm(f):
                return p
        return f

    def phase(self, inp: CoachInput) -> tuple[Phase, str]:
        f = self.force_evidence(inp)
        fn = float(np.linalg.norm(f))
        motion = np.asarray(inp.commanded_motion_m, dtype=float)
        speed = float(np.linalg.norm(motion)) / self.env_step_s
        # A held object's weight pulls the wrist straight down: that is a payload, not contact.
        payload = inp.gripper_closed and fn < self.payload_max_n and f[2] < -0.8 * fn
        if payload:
            fn = 0.0
        v = np.nan_to_num(np.asarray(inp.ee_velocity_m_per_s, dtype=float), nan=0.0)
        # Blocked motion is a lasting state: judged on the wrench now, not on the peak since the last
        # query (accelerating the hand's own inertia peaks at ~1 N; the sensor compensates only its
        # weight). Measured on LIBERO: peaks called free-space reaching "blocked" and softened it.
        f_now = np.nan_to_num(np.asarray(inp.wrench_base_n[:3], dtype=float), nan=0.0)
        fn_now = 0.0 if payload else float(np.linalg.norm(f_now))
        blocked = speed > 0.02 and float(np.linalg.norm(v)) < 0.2 * speed and fn_now > self.touch_n
        if blocked and fn < self.contact_n:
            self._last_contact_time_s = inp.time_s
            self._last_contact_dir = f / fn
            return (
                Phase.CONTACT,
                f"commanded {speed * 100:.0f} cm/s but moving {np.linalg.norm(v) * 100:.0f} cm/s",
            )
        if fn >= self.contact_n:
            self._last_contact_time_s = inp.time_s
            self._last_contact_dir = f / fn
            return Phase.CONTACT, f"|F| = {fn:.1f} N >= {self.contact_n:.0f} N"
        since = None if self._last_contact_time_s is None else inp.time_s - self._last_contact_time_s
        if since is not None and since <= self.retreat_window_s:
            norm = float(np.linalg.norm(motion))
            away = float(motion @ self._last_contact_dir) / (norm + 1e-12) if norm > 1e-6 else 0.0
            if speed > 1e-3 and (away > 0.3 or motion[2] > 0.5 * norm):
                return Phase.RETREAT, "contact ended; commanded motion leads away from it"
            if since <= self.contact_hold_s:
                return Phase.CONTACT, f"contact {since:.1f} s ago and the motion keeps to the surface"
        if fn > self.touch_n:
            return Phase.APPROACHING, f"light force {fn:.1f} N"
        if speed < self.approach_speed_m_per_s:
            down = " downward" if motion[2] < -0.5 * np.linalg.norm(motion) else ""
            return Phase.APPROACHING, f"slow{down} commanded motion {speed * 100:.1f} cm/s (near contact)"
        return Phase.FREE_MOTION, f"no contact, moving at {speed * 100:.1f} cm/s"

    def stiffness(self, phase: Phase, inp: CoachInput) -> np.ndarray:
        rng = inp.impedance_range
        # In Contact only the contact normal needs the lowest stiffness (it sets the force); the
        # tangential axes stay at the Approaching level so a stroke along the surface can still
        # follow the policy's targets against friction.
        level = Phase.APPROACHING if phase is Phase.CONTACT else phase
        k = np.full(3, rng.lerp(self.phase_fraction[level]))
        motion = np.asarray(inp.commanded_motion_m, dtype=float)
        primary = self.primary_axis(motion)
        role_transmit = inp.extra.get("motion_axis_role") == "transmit"
        if primary is None and phase is Phase.CONTACT and role_transmit:
            # a pause in a push (a chunk's last rows are zero once the policy believes it is there)
            # is still the push: measured on R1, the push axis at the range minimum stalled the box
            # 2-3 cm short of its target for up to 80 env steps
            primary = self._primary
        transmit = role_transmit and primary in (0, 1)
        if primary is not None:
            scale = np.full(3, self.constraint_axis_scale)
            scale[primary] = 1.0 if transmit else self.motion_axis_scale
            k = k * scale
        if phase is Phase.CONTACT:
            f = self.force_evidence(inp)
            if np.linalg.norm(f) < self.touch_n:  # held contact: the last contact direction
                f = self._last_contact_dir.copy()
            if transmit:
                k[primary] = rng.max_n_per_m  # the push itself: alpha_force bounds its force
            else:
                k[int(np.argmax(np.abs(f)))] = rng.min_n_per_m
        return rng.clip(k)

    def primary_axis(self, motion: np.ndarray) -> int | None:
        """The axis of the largest commanded motion, with hysteresis; None when not moving."""
        mag = np.abs(motion)
        if float(np.linalg.norm(motion)) <= 1e-4:
            return None
        best = int(np.argmax(mag))
        prev = self._primary
        if prev is not None and mag[best] <= self.primary_switch_ratio * mag[prev]:
            best = prev
        self._primary = best
        return best

    def advise(self, inp: CoachInput) -> Advice:
        phase, why = self.phase(inp)
        k = self.stiffness(phase, inp)
        return Advice(
            phase=phase,
            stiffness_n_per_m=k,
            damping_ns_per_m=self.damping_ratio * k,
            reason=why,
            source=self.name,
            time_s=inp.time_s,
        )
