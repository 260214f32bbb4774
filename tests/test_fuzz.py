"""Property tests (hypothesis): hostile input for the 1 kHz controller, the adaptor's tick, the VLM
reply parser and the msgpack codec (issue 12).

The fast suite runs a few hundred examples in all; ``test_controller_fuzz_drill`` (marked slow)
runs the issue's drill size, 10,000 controller examples of 30 ticks each (300,000 ticks).

Readings are a plausible synthetic arm (numpy, from a drawn seed) with hypothesis choosing which
inputs to break, where, how (one entry, all entries, a whole bad matrix) and with what (NaN, +/-inf,
+/-1e300, huge, tiny, zero, negative): generation stays cheap and failures shrink to the plan.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from arm_states import plausible_arm_state
from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import CoachInput, ImpedanceRange, Phase
from compliantvla.coach.rules import RuleCoach
from compliantvla.coach.vlm import (
    CoachReplyError,
    CombinedReply,
    ImpedanceReply,
    PhaseReply,
    parse_combined_reply,
    parse_impedance_reply,
    parse_phase_reply,
)
from compliantvla.controller import FRANKA_TORQUE_LIMIT_NM, Gains, ImpedanceController, rotvec_to_mat
from compliantvla.formats import RobotState
from compliantvla.motion import ApproachConfig, MotionConfig
from compliantvla.policies import msgpack_numpy

LIM = np.array(FRANKA_TORQUE_LIMIT_NM)
# FUZZ_EXAMPLES=5000 runs each fast property that many times (a deeper local hunt).
FAST = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")),
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

# --- hostile readings --------------------------------------------------------------------------

SPECIALS = [np.nan, np.inf, -np.inf, 1e300, -1e300, 1e12, -1e12, 0.0, 5e-324, 1e-300, -3.0, 1e3]
STATE_FIELDS = [
    "q_rad",
    "dq_rad_per_s",
    "tcp_pos_base_m",
    "tcp_rot_base",
    "jac_base",
    "mass_matrix",
    "coriolis_nm",
    "gravity_nm",
    "wrench_base_n",
    "time_s",
]
COMMAND_FIELDS = [
    "target_pos",
    "target_rot",
    "stiffness",
    "damping",
    "rot_stiffness",
    "rot_damping",
    "twist",
    "extra",
]


def bad_matrix(kind: str, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """A whole bad matrix of ``shape`` (m, n): singular, rank-deficient, indefinite, asymmetric,
    scaled, NaN."""
    m, n = shape
    if kind == "zeros":
        return np.zeros(shape)
    if kind == "rank1":
        u, v = rng.normal(size=m), rng.normal(size=n)
        return np.outer(u, v)
    if kind == "rank_deficient" and m == n:
        a = rng.normal(size=(n, n - 2))
        return a @ a.T
    if kind == "negative" and m == n:
        a = rng.normal(size=(n, n))
        return -(a @ a.T)
    if kind == "asymmetric":
        return rng.normal(0.0, 5.0, shape)
    if kind == "tiny":
        return 1e-300 * np.eye(m, n)
    if kind == "huge":
        return 1e300 * np.eye(m, n)
    return np.full(shape, np.nan)


MATRIX_KINDS = ["zeros", "rank1", "rank_deficient", "negative", "asymmetric", "tiny", "huge", "nan"]

corruption = st.tuples(
    st.sampled_from(STATE_FIELDS + COMMAND_FIELDS),
    st.sampled_from(["one", "all", "matrix"]),
    st.sampled_from(SPECIALS),
    st.sampled_from(MATRIX_KINDS),
    st.integers(0, 2**16),
)


def arm_state(rng: np.random.Generator) -> RobotState:
    """A plausible Panda-like reading (``arm_states.plausible_arm_state``), moving, with coriolis
    and a wrench."""
    s = plausible_arm_state(rng, max_joint_speed_rad_per_s=1.0)
    s.coriolis_nm[:] = rng.uniform(-0.05, 0.05, 7) * LIM
    s.wrench_base_n[:] = rng.normal(0.0, 10.0, 6)
    return s


class Command:
    """Target, gains, twist and extra wrench for one tick (the controller's other inputs)."""

    def __init__(self, s: RobotState, rng: np.random.Generator) -> None:
        self.target_pos = s.tcp_pos_base_m + rng.uniform(-0.05, 0.05, 3)
        self.target_rot = rotvec_to_mat(rng.uniform(-0.3, 0.3, 3)) @ s.tcp_rot_base
        self.stiffness = rng.uniform(10.0, 3000.0, 3)
        self.damping = rng.uniform(0.0, 300.0, 3)
        self.rot_stiffness = rng.uniform(1.0, 300.0, 3)
        self.rot_damping = rng.uniform(0.0, 30.0, 3)
        self.twist: np.ndarray | None = rng.uniform(-0.5, 0.5, 6) if rng.random() < 0.3 else None
        self.extra: np.ndarray | None = rng.uniform(-50.0, 50.0, 6) if rng.random() < 0.3 else None

    def gains(self) -> Gains:
        return Gains(self.stiffness, self.damping, self.rot_stiffness, self.rot_damping)


def corrupt(s: RobotState, cmd: Command, plan: tuple, rng: np.random.Generator) -> None:
    """Replace one input of ``s`` or ``cmd`` by a corrupted copy (its arrays are never written)."""
    name, how, value, matrix_kind, where = plan
    holder = s if name in STATE_FIELDS else cmd
    if name == "time_s":
        s.time_s = float(value)
        return
    old = getattr(holder, name)
    if old is None:
        old = np.zeros(6)
    arr = np.array(old, dtype=np.float64)
    if how == "one":
        arr.flat[where % arr.size] = value
    elif how == "all" or arr.ndim == 1:
        arr[...] = value
    else:
        arr = bad_matrix(matrix_kind, arr.shape, rng)
    setattr(holder, name, arr)


def check_tick(ctrl: ImpedanceController, s: RobotState, cmd: Command) -> np.ndarray:
    """One tick; the guarantees: no exception, finite M_eff > 0, finite torque within the limits."""
    m_eff = ctrl.prepare(s)
    assert m_eff.shape == (6,) and np.all(np.isfinite(m_eff)) and np.all(m_eff > 0)
    lam_p = ctrl.translational_inertia(s)
    assert np.all(np.isfinite(lam_p))
    tau = ctrl.compute(s, cmd.target_pos, cmd.target_rot, cmd.gains(), cmd.twist, cmd.extra)
    assert tau.shape == (7,) and np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= LIM)
    return tau


def run_controller_drill(seed: int, reset_plan: list, plan: list, n_ticks: int) -> None:
    """Reset on a (maybe corrupted) reading, ``n_ticks`` ticks with ``plan``'s corruptions, then
    three clean ticks that must run the law again (nothing poisoned).

    ``corrupt`` replaces arrays (it never writes into them), so each tick works on shallow copies
    of one base reading and command: cheap enough for the 300,000-tick drill.
    """
    rng = np.random.default_rng(seed)
    base = arm_state(rng)
    base_cmd = Command(base, rng)
    ctrl = ImpedanceController()
    s, cmd = copy.copy(base), copy.copy(base_cmd)
    for p in reset_plan:
        if p[0] in STATE_FIELDS:
            corrupt(s, cmd, p, rng)
    ctrl.reset(s)
    by_tick: dict[int, list] = {}
    for t, p in plan:
        by_tick.setdefault(t % n_ticks, []).append(p)
    for t in range(n_ticks):
        s, cmd = copy.copy(base), copy.copy(base_cmd)
        s.dq_rad_per_s = base.dq_rad_per_s + 0.01 * t  # the reading moves a little from tick to tick
        for p in by_tick.get(t, ()):
            corrupt(s, cmd, p, rng)
        check_tick(ctrl, s, cmd)
    events = ctrl.nonfinite_events
    assert events <= n_ticks + 1 and events <= sum(ctrl.fault_counts.values())
    for _ in range(3):
        check_tick(ctrl, base, base_cmd)
        assert ctrl.reading_ok, ctrl.last_fault
    assert ctrl.nonfinite_events == events  # clean readings raise no fault


@FAST
@given(
    seed=st.integers(0, 2**31),
    reset_plan=st.lists(corruption, max_size=2),
    plan=st.lists(st.tuples(st.integers(0, 9), corruption), max_size=8),
)
def test_controller_survives_any_reading(seed, reset_plan, plan):
    run_controller_drill(seed, reset_plan, plan, n_ticks=10)


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(
    seed=st.integers(0, 2**31),
    reset_plan=st.lists(corruption, max_size=3),
    plan=st.lists(st.tuples(st.integers(0, 29), corruption), max_size=20),
)
def test_controller_fuzz_drill(seed, reset_plan, plan):
    """The issue's drill: 10,000 examples x 30 ticks (+3 clean ones) = 330,000 ticks."""
    run_controller_drill(seed, reset_plan, plan, n_ticks=30)


def test_the_synthetic_arm_is_a_clean_reading():
    """The fuzz drills' premise: an uncorrupted synthetic reading raises no fault."""
    for seed in range(200):
        rng = np.random.default_rng(seed)
        s = arm_state(rng)
        ctrl = ImpedanceController()
        ctrl.reset(s)
        check_tick(ctrl, s, Command(s, rng))
        assert ctrl.reading_ok and ctrl.nonfinite_events == 0, ctrl.last_fault


# --- the adaptor's tick --------------------------------------------------------------------------

ADAPTOR_CONFIGS = [
    AdaptorConfig(),
    AdaptorConfig(motion=MotionConfig(enabled=True, feedforward=True)),
    AdaptorConfig(approach=ApproachConfig(enabled=True), contact_stiffness_n_per_m=5000.0),
    AdaptorConfig(reference_mass_kg=1.0, alpha_mode="norm", orientation_damping="lambda"),
]


def make_input() -> CoachInput:
    return CoachInput(0.0, "wipe", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))


@FAST
@given(
    seed=st.integers(0, 2**31),
    config=st.sampled_from(ADAPTOR_CONFIGS),
    row=hnp.arrays(np.float64, 7, elements=st.floats(-1.0, 1.0)),
    plan=st.lists(
        st.tuples(st.integers(0, 14), corruption.filter(lambda c: c[0] in STATE_FIELDS)),
        max_size=8,
    ),
    wrench=st.lists(st.sampled_from(SPECIALS), min_size=15, max_size=15),
)
def test_adaptor_tick_survives_any_reading(seed, config, row, plan, wrench):
    rng = np.random.default_rng(seed)
    ad = Adaptor(RuleCoach(), ImpedanceRange(300, 1500), config)
    s = arm_state(np.random.default_rng(seed))
    ad.reset(s, make_input)
    ad.set_action(s, row)
    by_tick: dict[int, list] = {}
    for t, p in plan:
        by_tick.setdefault(t, []).append(p)
    cmd = Command(s, rng)  # unused holder: adaptor plans corrupt state fields only
    for t in range(15):
        s = arm_state(np.random.default_rng(seed))
        s.time_s = t * 1e-3
        s.wrench_base_n[t % 6] = wrench[t]
        for p in by_tick.get(t, ()):
            corrupt(s, cmd, p, rng)
        tau = ad.tick(s)
        assert tau.shape == (7,) and np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= LIM)
        assert np.all(np.isfinite(ad.k_final)) and math.isfinite(ad.tank.energy_j)
        assert np.all(ad.alpha >= config.alpha_min - 1e-12) and np.all(ad.alpha <= 1.0)
    events = ad.controller.nonfinite_events
    s = arm_state(np.random.default_rng(seed))
    ad.set_action(s, row)  # a new row from a good reading: the target is good again
    for t in range(15, 18):
        s.time_s = t * 1e-3
        ad.tick(s)
        assert ad.controller.reading_ok, ad.controller.last_fault
    assert ad.controller.nonfinite_events == events


# --- the VLM reply parser ------------------------------------------------------------------------

json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=10**300, max_value=10**320),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["Contact", "free-motion", "APPROACHING", "Retreat", "Grasping", "1e999", "nan", "-5"]),
)
json_value = st.recursive(
    json_leaf,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12,
)
reply_keys = st.sampled_from(["phase", "K", "k", "D", "d", "stiffness", "damping", "reason", "kx", "x"])
reply_object = st.dictionaries(reply_keys | st.text(max_size=6), json_value, max_size=5)
good_number = st.floats(1e-3, 1e5) | st.integers(1, 10**5) | st.floats(1e-3, 1e5).map(str)
gain_triplet = st.one_of(
    st.lists(good_number, min_size=3, max_size=3),  # mostly well-formed: the valid path is exercised
    st.lists(good_number, min_size=3, max_size=3),
    st.fixed_dictionaries({"x": good_number, "y": good_number, "z": good_number}),
    st.lists(st.one_of(st.floats(allow_nan=True), st.integers(), st.text(max_size=5)), max_size=4),
)
phase_name = st.sampled_from(
    ["Free_motion", "free-motion", "FREE MOTION", "Approaching", "contact", "Retreat", "Grasping", ""]
)
plausible_object = st.fixed_dictionaries(
    {"phase": phase_name | json_value, "K": gain_triplet | json_value},
    optional={"D": gain_triplet | json_value, "reason": json_value},
)


def as_reply_text(draw_obj, wrapper: str) -> str:
    text = json.dumps(draw_obj, allow_nan=True)
    return {
        "bare": text,
        "fence": f"Sure!\n```json\n{text}\n```\n",
        "prose": f"The answer is {text} hope it helps",
        "trailing_comma": text[:-1] + ",}" if text.endswith("}") else text,
        "truncated": text[: len(text) // 2],
    }[wrapper]


def assert_valid(reply) -> None:
    if isinstance(reply, PhaseReply):
        assert isinstance(reply.phase, Phase)
    if isinstance(reply, ImpedanceReply):
        k = reply.stiffness_n_per_m
        assert len(k) == 3 and all(math.isfinite(x) and x > 0 for x in k)
        if reply.damping_ns_per_m is not None:
            d = reply.damping_ns_per_m
            assert len(d) == 3 and all(math.isfinite(x) and x >= 0 for x in d)
    assert isinstance(reply.reason, str)


PARSERS = [
    (parse_phase_reply, PhaseReply),
    (parse_impedance_reply, ImpedanceReply),
    (parse_combined_reply, CombinedReply),
]


@FAST
@given(
    parser=st.sampled_from(PARSERS),
    obj=reply_object | plausible_object,
    wrapper=st.sampled_from(["bare", "fence", "prose", "trailing_comma", "truncated"]),
)
def test_reply_parser_returns_valid_advice_or_raises_coach_reply_error(parser, obj, wrapper):
    parse, model = parser
    try:
        reply = parse(as_reply_text(obj, wrapper))
    except CoachReplyError:
        return
    assert isinstance(reply, model)
    assert_valid(reply)


@FAST
@given(
    parser=st.sampled_from(PARSERS),
    text=st.one_of(
        st.none(),
        st.text(max_size=200),
        st.text(alphabet='{}[]":,0123456789.eE-+ \nKDphase', max_size=200),
        st.integers(0, 6000).map(lambda n: '{"K": [' + "9" * n + ", 1, 1]}"),
        st.integers(1, 3000).map(lambda n: "[" * n + '{"phase": "Contact"}' + "]" * n),
        st.integers(1, 3000).map(lambda n: '{"phase": "Contact", "reason": ' + "[" * n + "]" * n + "}"),
    ),
)
def test_reply_parser_on_hostile_text(parser, text):
    parse, model = parser
    try:
        reply = parse(text)
    except CoachReplyError:
        return
    assert isinstance(reply, model)
    assert_valid(reply)


def test_reply_parser_huge_integers_are_a_reply_error():
    """Found by the fuzzing: a 400-digit K raised OverflowError and a 5000-digit one ValueError
    (Python's int-string limit) out of the parser instead of CoachReplyError."""
    for digits in (400, 5000):
        with pytest.raises(CoachReplyError):
            parse_impedance_reply('{"K": [' + "9" * digits + ", 1, 1]}")
    assert parse_impedance_reply('{"K": [' + "9" * 300 + ", 1, 1]}").stiffness_n_per_m[1] == 1.0


# --- the msgpack codec ---------------------------------------------------------------------------

CODEC_DTYPES = [
    np.dtype(x)
    for x in (
        "bool",
        "<i1",
        "<i2",
        "<i4",
        "<i8",
        "<u1",
        "<u2",
        "<u4",
        "<u8",
        "<f2",
        "<f4",
        "<f8",
        ">f8",
        ">i4",
    )
] + [np.dtype("<U3"), np.dtype("|S4")]


@st.composite
def nd_arrays(draw) -> np.ndarray:
    dtype = draw(st.sampled_from(CODEC_DTYPES))
    shape = draw(hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))
    return draw(hnp.arrays(dtype, shape))


codec_leaf = st.one_of(
    nd_arrays(),
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=False),
    st.text(max_size=10),
    st.binary(max_size=10),
    # (np.float64 is a Python float: msgpack writes it as one, so it comes back as a float)
    st.sampled_from([np.float32(1.5), np.int64(-7), np.bool_(True), np.uint8(200), np.float32(np.nan)]),
)
codec_tree = st.recursive(
    codec_leaf,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=10,
)


def assert_same(a, b) -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        assert b.flags.writeable
        if a.dtype.kind == "f":
            assert np.array_equal(a, b, equal_nan=True)
        else:
            assert np.array_equal(a, b)
    elif isinstance(a, np.generic):
        assert type(b) is type(a)
        assert (a == b) or (a != a and b != b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


@FAST
@given(tree=codec_tree)
def test_codec_round_trips_nested_arrays(tree):
    assert_same(tree, msgpack_numpy.unpackb(msgpack_numpy.packb(tree)))


tagged_map = st.fixed_dictionaries(
    {},
    optional={
        b"__ndarray__": st.booleans() | st.none(),
        b"__npgeneric__": st.booleans(),
        b"data": st.binary(max_size=16)
        | st.integers(-(2**63), 2**64 - 1)  # what msgpack can carry
        | st.text(max_size=4)
        | st.floats()
        | st.none(),
        b"dtype": st.sampled_from(["<f4", "<i8", "|b1", "<U2", "|S0", "<M8[s]", "zz", "", "O", "<c8", "V4"])
        | st.integers(-(2**63), 2**64 - 1)
        | st.none()
        | st.lists(st.text(max_size=3), max_size=2),
        b"shape": st.lists(
            st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=2) | st.none(), max_size=4
        )
        | st.integers(-(2**63), 2**64 - 1)
        | st.none(),
    },
)


def unpack_or_value_error(data: bytes) -> None:
    """Decodes, or raises ValueError (the codec's documented error); anything else fails the test."""
    with contextlib.suppress(ValueError):
        msgpack_numpy.unpackb(data)


@FAST
@given(data=st.binary(max_size=64))
def test_codec_hostile_bytes_raise_value_error(data):
    unpack_or_value_error(data)


@FAST
@given(
    tree=codec_tree,
    cut=st.integers(0, 10**6),
    flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=4),
)
def test_codec_damaged_frames_raise_value_error(tree, cut, flips):
    frame = bytearray(msgpack_numpy.packb(tree))
    for pos, byte in flips:
        if frame:
            frame[pos % len(frame)] = byte
    unpack_or_value_error(bytes(frame[: cut % (len(frame) + 1)]))
    unpack_or_value_error(bytes(frame))


@FAST
@given(obj=tagged_map)
def test_codec_hostile_tagged_maps_raise_value_error(obj):
    unpack_or_value_error(msgpack.packb(obj, use_bin_type=True))
