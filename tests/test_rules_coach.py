import numpy as np

from compliantvla.coach.base import Advice, CoachInput, ImpedanceRange, Phase
from compliantvla.coach.rules import RuleCoach

RANGE = ImpedanceRange(300.0, 1500.0)


def inp(t=0.0, force=(0, 0, 0), motion=(0.02, 0, 0), role="free"):
    return CoachInput(
        time_s=t,
        instruction="wipe the whiteboard",
        wrench_base_n=np.array([*force, 0, 0, 0.0]),
        ee_velocity_m_per_s=np.zeros(3),
        gripper_closed=True,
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
    k = {}
    for ph in Phase:
        k[ph] = c.stiffness(ph, inp(motion=(0, 0, 0)))
    assert k[Phase.FREE_MOTION].min() > k[Phase.APPROACHING].max()
    assert np.allclose(k[Phase.APPROACHING], k[Phase.RETREAT])
    assert k[Phase.APPROACHING].min() > k[Phase.CONTACT].max()
    assert np.all(k[Phase.FREE_MOTION] <= RANGE.max_n_per_m) and np.all(k[Phase.CONTACT] >= RANGE.min_n_per_m)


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
    assert a.stiffness_n_per_m[2] == RANGE.min_n_per_m


def test_nan_force_does_not_crash_and_advice_validates():
    a = RuleCoach().advise(inp(force=(np.nan, 0, 0)))
    assert isinstance(a, Advice) and np.all(np.isfinite(a.stiffness_n_per_m))
