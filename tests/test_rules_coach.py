import numpy as np

from compliantvla.coach.base import Advice, CoachInput, ImpedanceRange, Phase
from compliantvla.coach.rules import RuleCoach

RANGE = ImpedanceRange(300.0, 1500.0)


def inp(t=0.0, force=(0, 0, 0), motion=(0.02, 0, 0), role="free", velocity=None, gripper_closed=True):
    return CoachInput(
        time_s=t,
        instruction="wipe the whiteboard",
        wrench_base_n=np.array([*force, 0, 0, 0.0]),
        ee_velocity_m_per_s=np.array(velocity if velocity is not None else np.array(motion) / 0.05),
        gripper_closed=gripper_closed,
        commanded_motion_m=np.array(motion),
        impedance_range=RANGE,
        extra={"motion_axis_role": role},
    )


def test_phases_from_synthetic_signals():
    c = RuleCoach()
    assert c.advise(inp(0.0, motion=(0.02, 0, 0))).phase is Phase.FREE_MOTION  # 40 cm/s, no force
    assert c.advise(inp(0.5, motion=(0, 0, -0.003))).phase is Phase.APPROACHING  # slow descent
    assert (
        c.advise(inp(1.0, force=(0, 0, 1.5), motion=(0.02, 0, 0))).phase is Phase.APPROACHING
    )  # light touch
    assert c.advise(inp(1.5, force=(0, 0, 8.0), motion=(0.01, 0, 0))).phase is Phase.CONTACT
    # contact ended, commanded motion goes up (along the last contact force): retreat
    assert c.advise(inp(2.0, motion=(0, 0, 0.01))).phase is Phase.RETREAT
    # long after the contact, the same motion is free motion again
    assert c.advise(inp(5.0, motion=(0, 0, 0.02))).phase is Phase.FREE_MOTION


def test_phase_hierarchy_of_stiffness():
    c = RuleCoach()
    k = {ph: c.stiffness(ph, inp(force=(0, 0, -8.0), motion=(0, 0, 0))) for ph in Phase}
    assert k[Phase.FREE_MOTION].min() > k[Phase.APPROACHING].max()
    assert np.allclose(k[Phase.APPROACHING], k[Phase.RETREAT])
    # Contact: the normal (z, where the force is) is the most compliant; tangential at Approaching level.
    assert k[Phase.CONTACT][2] == RANGE.min_n_per_m < k[Phase.APPROACHING].min()
    assert np.allclose(k[Phase.CONTACT][:2], k[Phase.APPROACHING][:2])
    assert k[Phase.CONTACT].mean() < k[Phase.APPROACHING].mean() < k[Phase.FREE_MOTION].mean()
    assert np.all(k[Phase.FREE_MOTION] <= RANGE.max_n_per_m) and np.all(k[Phase.CONTACT] >= RANGE.min_n_per_m)


def test_contact_is_held_while_the_motion_keeps_to_the_surface():
    c = RuleCoach()
    assert c.advise(inp(0.0, force=(0, 0, 8.0), motion=(0.01, 0, 0))).phase is Phase.CONTACT
    # the pad skipped off the board for an instant: still Contact, normal axis still compliant
    a = c.advise(inp(0.5, force=(0, 0, 0.2), motion=(0.01, 0, 0)))
    assert a.phase is Phase.CONTACT and a.stiffness_n_per_m[2] == RANGE.min_n_per_m
    assert c.advise(inp(1.8, force=(0, 0, 0.0), motion=(0.02, 0, 0))).phase is Phase.FREE_MOTION


def test_force_peak_since_last_query_counts_as_evidence():
    c = RuleCoach()
    i = inp(0.0, force=(0, 0, 0.5), motion=(0.02, 0, 0))
    i.extra["force_peak_n"] = np.array([0.0, 0.0, 12.0])
    assert c.advise(i).phase is Phase.CONTACT


def test_motion_axis_rule_and_contact_normal():
    c = RuleCoach()
    a = c.advise(inp(force=(0, 0, 0), motion=(0.02, 0, 0)))
    assert a.stiffness_n_per_m[0] < a.stiffness_n_per_m[1] == a.stiffness_n_per_m[2]
    a = c.advise(inp(force=(2.0, 0, -10.0), motion=(0.01, 0.0, 0.0)))
    assert a.phase is Phase.CONTACT
    assert a.stiffness_n_per_m[2] == RANGE.min_n_per_m  # contact normal is the most compliant axis
    assert np.allclose(a.damping_ns_per_m, 0.15 * a.stiffness_n_per_m)


def test_transmit_role_keeps_the_push_axis_stiff():
    c = RuleCoach()
    a = c.advise(inp(force=(-12.0, 0, 4.0), motion=(0.01, 0, 0), role="transmit"))
    assert a.phase is Phase.CONTACT
    assert a.stiffness_n_per_m[0] == RANGE.max_n_per_m
    assert a.stiffness_n_per_m[2] > RANGE.min_n_per_m  # no soft vertical axis to ride up the face
    # a vertical motion never "transmits": pressing down onto the table keeps the normal compliant
    c.reset()
    a = c.advise(inp(force=(0, 0, 20.0), motion=(0, 0, -0.01), role="transmit"))
    assert a.stiffness_n_per_m[2] == RANGE.min_n_per_m


def test_a_pause_in_a_push_keeps_the_push_axis_stiff():
    """A chunk's last rows are zero once the policy believes it is there: the push goes on after
    them, so a query that sees no commanded motion keeps the push axis at the range maximum (it
    went to the minimum, the contact normal, and R1's box stalled 2-3 cm short of its target)."""
    c = RuleCoach()
    c.advise(inp(force=(-12.0, 0, 4.0), motion=(0.01, 0, 0), role="transmit"))
    a = c.advise(inp(t=0.5, force=(-12.0, 0, 4.0), motion=(0, 0, 0), velocity=(0.0, 0, 0), role="transmit"))
    assert a.phase is Phase.CONTACT and a.stiffness_n_per_m[0] == RANGE.max_n_per_m
    # without a push before it (or with the free role) the contact normal still goes soft
    for role, first in (("transmit", None), ("free", (0.01, 0, 0))):
        c.reset()
        if first is not None:
            c.advise(inp(force=(-12.0, 0, 4.0), motion=first, role=role))
        a = c.advise(inp(t=0.5, force=(-12.0, 0, 4.0), motion=(0, 0, 0), velocity=(0.0, 0, 0), role=role))
        assert a.stiffness_n_per_m[0] == RANGE.min_n_per_m, role


def test_primary_axis_has_hysteresis():
    c = RuleCoach()
    assert c.primary_axis(np.array([0.01, 0.0, -0.008])) == 0
    assert c.primary_axis(np.array([0.009, 0.0, -0.01])) == 0  # z not 1.5x larger: stays x
    assert c.primary_axis(np.array([0.002, 0.0, -0.01])) == 2


def test_nan_force_does_not_crash_and_advice_validates():
    a = RuleCoach().advise(inp(force=(np.nan, 0, 0)))
    assert isinstance(a, Advice) and np.all(np.isfinite(a.stiffness_n_per_m))


def test_payload_weight_is_not_contact_and_a_blocked_motion_is():
    c = RuleCoach()
    # a held 0.5 kg object: 4.9 N straight down on the wrist, moving freely at 40 cm/s
    assert c.advise(inp(0.0, force=(0, 0, -4.9), motion=(0.02, 0, 0))).phase is Phase.FREE_MOTION
    # the same force with an open gripper is contact
    assert (
        c.advise(inp(1.0, force=(0, 0, -4.9), motion=(0.02, 0, 0), gripper_closed=False)).phase
        is Phase.CONTACT
    )
    c.reset()
    # commanded 20 cm/s, not moving, only 2 N measured: blocked by something -> contact
    a = c.advise(inp(0.0, force=(-2.0, 0, 0), motion=(0.01, 0, 0), velocity=(0.0, 0, 0)))
    assert a.phase is Phase.CONTACT and "moving 0 cm/s" in a.reason


def test_a_force_peak_alone_does_not_make_a_slow_motion_blocked():
    """Accelerating the hand peaks the wrist force at ~1 N in free space; with the force back at 0
    a slowly following arm is not blocked (LIBERO's heavy arm follows at ~15 % of the command)."""
    c = RuleCoach()
    i = inp(0.0, force=(0.1, 0, 0), motion=(0.034, 0, 0), velocity=(0.09, 0, 0))
    i.extra["force_peak_n"] = np.array([1.5, 0.0, 0.0])
    assert c.advise(i).phase is not Phase.CONTACT
    c.reset()
    i = inp(0.0, force=(2.0, 0, 0), motion=(0.034, 0, 0), velocity=(0.09, 0, 0))
    assert c.advise(i).phase is Phase.CONTACT  # the same motion against 2 N now: blocked
