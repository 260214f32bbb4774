"""Issue 12, item 1: the controller and the adaptor's tick survive any reading (deterministic drills).

Each test replays one measured problem (singular M, bad coriolis at reset, bad gravity, windup)
or one fault response on a synthetic 7-joint arm; tests/test_fuzz.py throws random readings at it.
"""

import numpy as np
import pytest

from arm_states import plausible_arm_state
from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import CoachInput, ImpedanceRange
from compliantvla.coach.rules import RuleCoach
from compliantvla.controller import (
    FAULT_KINDS,
    FRANKA_TORQUE_LIMIT_NM,
    Gains,
    ImpedanceController,
    rotvec_to_mat,
)
from compliantvla.formats import RobotState
from compliantvla.motion import ApproachConfig, MotionConfig

LIM = np.array(FRANKA_TORQUE_LIMIT_NM)
GAINS = Gains(np.full(3, 1500.0), np.full(3, 90.0), np.full(3, 150.0), np.full(3, 17.0))


def arm_state(seed: int = 0) -> RobotState:
    """A plausible Panda-like reading (``arm_states.plausible_arm_state``) from a seed."""
    return plausible_arm_state(np.random.default_rng(seed))


def tick(ctrl: ImpedanceController, s: RobotState, dp=(0.0, 0.0, 0.0), gains: Gains = GAINS) -> np.ndarray:
    ctrl.prepare(s)
    return ctrl.compute(s, s.tcp_pos_base_m + np.asarray(dp), s.tcp_rot_base, gains)


def started(s: RobotState) -> ImpedanceController:
    c = ImpedanceController()
    c.reset(s)
    return c


def test_normal_readings_count_no_fault():
    for seed in range(20):
        s = arm_state(seed)
        c = started(s)
        for _ in range(10):
            tau = tick(c, s, (0.01, -0.02, 0.0))
            assert c.reading_ok
        assert np.all(np.abs(tau) <= LIM)
        assert c.nonfinite_events == 0 and sum(c.fault_counts.values()) == 0
        assert set(c.fault_counts) == set(FAULT_KINDS)


def rank_deficient(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[:, 6] = 0.0
    out[6, :] = 0.0
    return out


BAD_MASS = {
    "zeros": lambda m: np.zeros_like(m),
    "rank_deficient": rank_deficient,
    "nan": lambda m: np.full_like(m, np.nan),
    "inf": lambda m: np.full_like(m, np.inf),
    "negative_definite": lambda m: -m,
    "tiny": lambda m: 1e-300 * np.eye(7),
    "huge": lambda m: 1e300 * np.eye(7),
}


@pytest.mark.parametrize("bad", list(BAD_MASS))
def test_singular_mass_runs_on_the_last_good_one(bad):
    """Before issue 12, zeros/rank-deficient M raised LinAlgError out of prepare (an episode ended
    as ``error``) and -M gave a negative M_eff. Now the tick is the one a good M gives, bit for bit."""
    s = arm_state(1)
    clean, glitch = started(s), started(s)
    good_m = s.mass_matrix.copy()
    for i in range(20):
        ref = tick(clean, s, (0.02, 0.0, 0.0))
        m_eff_ref = clean.last_lambda.diagonal().copy()
        if i == 10:
            s.mass_matrix[:] = BAD_MASS[bad](good_m)
        got = tick(glitch, s, (0.02, 0.0, 0.0))
        s.mass_matrix[:] = good_m
        assert np.array_equal(got, ref)
        assert np.array_equal(glitch.last_lambda.diagonal(), m_eff_ref)
    assert glitch.fault_counts["singular_mass"] == 1 and glitch.nonfinite_events == 1
    assert sum(glitch.fault_counts.values()) == 1


@pytest.mark.parametrize("bad", list(BAD_MASS))
def test_singular_mass_before_any_good_one_gives_a_usable_lambda(bad):
    s = arm_state(2)
    c = started(s)
    s.mass_matrix[:] = BAD_MASS[bad](s.mass_matrix)
    m_eff = c.prepare(s)
    tau = c.compute(s, s.tcp_pos_base_m + 0.01, s.tcp_rot_base, GAINS)
    assert np.all(np.isfinite(m_eff)) and np.all(m_eff > 0)
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= LIM)
    assert c.fault_counts["singular_mass"] == 1
    assert np.max(m_eff) <= 2e6 and np.min(m_eff) >= 1e-4  # within the effective-inertia bounds


@pytest.mark.parametrize(("value", "kind"), [(np.nan, "nonfinite_input"), (1e300, "absurd_input")])
def test_bad_coriolis_at_reset_seeds_zero(value, kind):
    """Before: NaN coriolis at reset made every later torque NaN with nonfinite_events 0, and 1e300
    saturated every joint for the whole run."""
    s = arm_state(3)
    clean = started(s)
    s.coriolis_nm[:] = value
    c = started(s)
    s.coriolis_nm[:] = 0.0
    assert c.fault_counts[kind] == 1 and c.nonfinite_events == 1
    for _ in range(200):
        assert np.array_equal(tick(c, s), tick(clean, s))
    assert c.nonfinite_events == 1


@pytest.mark.parametrize(("value", "kind"), [(np.nan, "nonfinite_gravity"), (1e300, "absurd_gravity")])
def test_bad_gravity_keeps_the_last_good_gravity(value, kind):
    """Before: a NaN gravity dropped gravity compensation in one tick (23 Nm on R2's joint 4), 1e300
    saturated every joint. Now a held pose's torque does not move."""
    s = arm_state(4)
    c = started(s)
    taus = []
    for i in range(60):
        if i == 50:
            good = s.gravity_nm.copy()
            s.gravity_nm[:] = value
            taus.append(tick(c, s))
            s.gravity_nm[:] = good
        else:
            taus.append(tick(c, s))
    taus = np.array(taus)
    assert np.array_equal(taus[50], taus[49]) and np.array_equal(taus[51], taus[49])
    assert c.fault_counts[kind] == 1 and c.nonfinite_events == 1


def test_a_fault_ramps_the_own_torque_to_zero_at_the_rate_limit_with_gravity_on():
    s = arm_state(5)
    c = started(s)
    for _ in range(150):
        tau = tick(c, s, (0.05, 0.0, -0.03))
    own = tau - s.gravity_nm
    assert np.max(np.abs(own)) > 5.0  # a real command to ramp down
    good_dq = s.dq_rad_per_s.copy()
    s.dq_rad_per_s[2] = np.nan
    for _ in range(100):
        tau = tick(c, s, (0.05, 0.0, -0.03))
        step = np.clip(own, -1.0, 1.0)
        own = own - step
        assert np.allclose(tau - s.gravity_nm, own, atol=1e-9)
        assert not c.reading_ok
    assert np.allclose(tau, s.gravity_nm, atol=1e-9)  # limp, gravity-compensated
    assert c.fault_counts["nonfinite_input"] == 100 and c.nonfinite_events == 100
    s.dq_rad_per_s[:] = good_dq
    tau = tick(c, s, (0.05, 0.0, -0.03))
    assert c.reading_ok and np.max(np.abs(tau - s.gravity_nm)) <= 1.0 + 1e-9  # resumes, rate-limited


@pytest.mark.parametrize("hold_ticks", [50, 250])
def test_no_windup_the_output_leaves_the_limit_on_the_next_tick(hold_ticks):
    """Before: after a 50-tick hold at the largest error the limiter memory was 50 Nm against joint
    5's 12 Nm and the output stayed at +12 Nm for 38 ticks after the target reversed."""
    s = arm_state(6)
    c = started(s)
    big = Gains(np.full(3, 3000.0), np.zeros(3), np.full(3, 300.0), np.zeros(3))
    rot_p, rot_n = rotvec_to_mat(np.full(3, 0.5)), rotvec_to_mat(np.full(3, -0.5))
    for _ in range(hold_ticks):
        c.prepare(s)
        held = c.compute(s, s.tcp_pos_base_m + 0.05, rot_p @ s.tcp_rot_base, big)
    at_limit = np.abs(held) >= LIM - 1e-9
    assert at_limit.any()  # the drill saturates joints
    c.prepare(s)
    rev = c.compute(s, s.tcp_pos_base_m - 0.05, rot_n @ s.tcp_rot_base, big)
    # every saturated joint whose command reversed leaves its limit by exactly the rate limit
    turned = at_limit & (np.sign(rev - held) == -np.sign(held))
    assert turned.any()
    assert np.allclose(np.abs(rev[turned]), LIM[turned] - 1.0)


ABSURD_COMMANDS = {
    "negative_stiffness": dict(gains=Gains(np.full(3, -10.0), np.full(3, 90.0), np.full(3, 1.0), np.ones(3))),
    "huge_damping": dict(gains=Gains(np.full(3, 10.0), np.full(3, 1e9), np.full(3, 1.0), np.ones(3))),
    "nan_gain": dict(gains=Gains(np.full(3, np.nan), np.full(3, 90.0), np.full(3, 1.0), np.ones(3))),
    "far_target": dict(dp=np.array([1e3, 0.0, 0.0])),
    "nan_target": dict(dp=np.array([np.nan, 0.0, 0.0])),
    "scaled_rotation": dict(rot_scale=2.0),
    "twist": dict(twist=np.r_[1e3, 0, 0, 0, 0, 0]),
    "wrench": dict(extra=np.r_[0, 0, 1e9, 0, 0, 0]),
    "inf_wrench": dict(extra=np.r_[0, 0, np.inf, 0, 0, 0]),
}


@pytest.mark.parametrize("name", list(ABSURD_COMMANDS))
def test_absurd_or_nonfinite_commands_take_the_safe_response(name):
    spec = ABSURD_COMMANDS[name]
    s = arm_state(7)
    c = started(s)
    for _ in range(30):
        tau = tick(c, s, (0.03, 0.0, 0.0))
    own = tau - s.gravity_nm
    c.prepare(s)
    tau = c.compute(
        s,
        s.tcp_pos_base_m + spec.get("dp", 0.0),
        spec.get("rot_scale", 1.0) * s.tcp_rot_base,
        spec.get("gains", GAINS),
        spec.get("twist"),
        spec.get("extra"),
    )
    assert np.allclose(tau - s.gravity_nm, own - np.clip(own, -1.0, 1.0), atol=1e-9)
    kind = "nonfinite_input" if name.startswith(("nan", "inf")) else "absurd_input"
    assert c.fault_counts[kind] == 1 and c.nonfinite_events == 1, c.fault_counts


def test_bad_q_at_reset_takes_the_first_good_q_as_posture():
    s = arm_state(8)
    good_q = s.q_rad.copy()
    s.q_rad[0] = np.nan
    c = started(s)
    assert c.fault_counts["nonfinite_input"] == 1
    tau = tick(c, s)  # still NaN: the safe response, the posture target still open
    assert np.all(np.isfinite(tau))
    s.q_rad[:] = good_q
    tick(c, s)
    assert np.array_equal(c.q_nominal, good_q)


# --- the adaptor's tick --------------------------------------------------------------------------


def make_input() -> CoachInput:
    return CoachInput(0.0, "wipe", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))


ADAPTOR_CONFIGS = {
    "default": AdaptorConfig(),
    "motion": AdaptorConfig(motion=MotionConfig(enabled=True, feedforward=True)),
    "approach": AdaptorConfig(approach=ApproachConfig(enabled=True), contact_stiffness_n_per_m=5000.0),
    "scaled_norm_alpha": AdaptorConfig(
        reference_mass_kg=1.0, alpha_mode="norm", orientation_damping="lambda"
    ),
}


@pytest.mark.parametrize("cfg_name", list(ADAPTOR_CONFIGS))
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e300])
def test_adaptor_tick_survives_bad_wrenches(cfg_name, value):
    """alpha, the force low-pass, the tank and the approach limiter with NaN/inf/huge wrenches."""
    s = arm_state(9)
    ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), ADAPTOR_CONFIGS[cfg_name])
    ad.reset(s, make_input)
    ad.set_action(s, np.array([0.05, 0.0, -0.05, 0.0, 0.0, 0.0, -1.0]))  # slow: guarded approach
    for i in range(120):
        s.time_s = i * 1e-3
        s.wrench_base_n[:] = value if 40 <= i < 60 else 0.0
        tau = ad.tick(s)
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= LIM)
        if 40 <= i < 60:
            assert np.allclose(ad.alpha, ad.config.alpha_min)  # the most compliant choice
        assert np.all(np.isfinite(ad.k_final)) and np.isfinite(ad.tank.energy_j)
        assert np.all(np.isfinite(ad._force_lp))
    assert ad.controller.nonfinite_events == 0  # a bad wrench is the adaptor's input, not the law's


@pytest.mark.parametrize("cfg_name", list(ADAPTOR_CONFIGS))
def test_adaptor_tick_is_not_poisoned_by_a_nan_reading(cfg_name):
    """NaN pose, velocity, clock and Jacobian on some ticks: no exception, and once the readings are
    good again the law runs on every tick (no NaN left in the target, gains or tank)."""
    s = arm_state(10)
    ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), ADAPTOR_CONFIGS[cfg_name])
    ad.reset(s, make_input)
    ad.set_action(s, np.array([0.2, 0.0, -0.1, 0.1, 0.0, 0.0, -1.0]))
    fields = ["tcp_pos_base_m", "tcp_rot_base", "dq_rad_per_s", "jac_base", "mass_matrix", "q_rad"]
    for i in range(200):
        s.time_s = np.nan if i == 30 else i * 1e-3
        saved = None
        if 20 <= i < 20 + len(fields):
            name = fields[i - 20]
            saved = (name, getattr(s, name).copy())
            getattr(s, name).flat[0] = np.nan
        tau = ad.tick(s)
        if saved is not None:
            getattr(s, saved[0])[...] = saved[1]
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= LIM)
    faults = ad.controller.nonfinite_events
    assert faults == len(fields)
    for i in range(200, 260):
        s.time_s = i * 1e-3
        ad.tick(s)
        assert ad.controller.reading_ok
    assert ad.controller.nonfinite_events == faults
    assert np.all(np.isfinite(ad.target_pos_base_m)) and np.all(np.isfinite(ad.target_rot_base))
    assert np.isfinite(ad._last_contact_s) or ad._last_contact_s == -np.inf
