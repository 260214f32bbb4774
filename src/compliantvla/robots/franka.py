"""The real Franka (Panda, FR3) through ``pylibfranka``: a 1 kHz torque loop in its own thread.

Two sides, one process (the robot client):

- the **control loop** (``ControlLoop``, a thread): ``robot.start_torque_control()``, then per
  1 ms cycle ``state, dt = ctrl.readOnce()``, the state into a preallocated ``RobotState``
  (``robot.load_model()``: mass, Coriolis, the zero Jacobian, flat column-major), the active *law*
  computes torques, the safety checks, ``ctrl.writeOnce(Torques(tau))``, one sample into the
  recorder's ring. The laws are the same code as in simulation: ``AdaptorLaw`` calls
  ``Adaptor.tick`` (coach advice, alpha, the VIC), ``BaselineLaw`` the stiff fixed impedance of
  our MuJoCo scenes (``envs/mujoco/scene.py``), ``HomeLaw`` a joint-space move. The robot adds
  gravity itself, so ``RobotState.gravity_nm`` is 0 here (the controller adds it after its rate
  limiter: adding the model's gravity would count it twice); Coriolis is ours to add, as in
  franka_ros' Cartesian impedance example. The loop does no logging, no network besides libfranka,
  no camera work and no waiting; what it allocates are numpy temporaries of the control law
  (the cyclic garbage collector is off while the loop runs, see ``FrankaEnv``).
- the **env-step side** (the caller's thread: policy chunks, coach, traces) exchanges with it
  through single-writer slots: ``CommandSlot`` (the action row, written by the env side, taken by
  the loop at its next tick), ``StateSnapshot`` (the latest state, written by the loop under a
  sequence lock) and ``SampleRing`` (1 kHz samples, written by the loop, drained by ``Recorder``;
  when it is full the loop drops the sample and counts it instead of waiting). The env side
  never blocks the loop: it waits for the loop's tick counter, not the other way round.

libfranka reuses the last torque for a missed cycle and aborts after 20 missed cycles in a row;
it also stops on a torque step larger than its rate limit. The loop reports per episode the
tick period (robot time and wall time) p50/p99/max and the missed cycles, and in sim mode (a
loopback address: the protocol simulator does not enforce the robot's reflexes) emulates the
missed-cycle rule, so passing in sim predicts passing on the robot. The torque-rate and
torque-range reflexes cannot trip on either: on every address the loop itself applies the final
saturation and rate limit (libfranka's ``limitRate``), counting the ticks where it had to, and
stops the motion when the TCP leaves the workspace box, moves faster than the maximum EE speed
or a joint comes within the margin of its limit.

The wrench: ``O_F_ext_hat_K`` on a robot (``RobotWrench``), or the simulator's simulated F/T
sensor in hardware-in-the-loop runs (``HilWrench``, ``robots/hil.py``): franky-sim reports
``O_F_ext_hat_K`` as zero.
"""

from __future__ import annotations

import contextlib
import gc
import ipaddress
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from compliantvla.controller import FRANKA_TORQUE_LIMIT_NM, Gains, ImpedanceController
from compliantvla.formats import Observation, RobotState, TaskSpec, row_to_target
from compliantvla.robots import hil
from compliantvla.robots.cameras import Camera, FrameAgeLog, open_cameras
from compliantvla.rotations import mat_to_rotvec

CYCLE_S = 0.001  # libfranka's control period
LIBFRANKA_MAX_MISSED_IN_A_ROW = 20
LOOP_SWITCH_INTERVAL_S = 0.0002  # the GIL switch interval while an episode runs (sys.setswitchinterval)

# joint limits [rad] (Franka's datasheets)
JOINT_LIMITS_RAD = {
    "fr3": (
        (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159),
        (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159),
    ),
    "panda": (
        (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973),
        (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973),
    ),
}
HOME_Q_RAD = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.7853981634)  # envs/mujoco/robot.py


class FrankaError(RuntimeError):
    """The robot stopped: a libfranka control exception, an emulated reflex or a safety stop.
    The message is one line (what and why)."""


def is_loopback(address: str) -> bool:
    """Whether ``address`` is a loopback address (``127.x.y.z``, ``::1``, ``localhost``)."""
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class FrankaSafetyConfig:
    """The limits the robot path runs under, set explicitly and printed before any motion.

    Collision thresholds go to ``Robot.set_collision_behavior`` (the robot's own reflex: above the
    upper threshold it stops). The joint margin, the workspace box and the maximum EE speed are
    checked by the control loop every tick: a breach ends the motion at once.
    """

    robot_model: str = "fr3"  # "fr3" or "panda": the joint limits
    # set_collision_behavior: contact above lower, collision (reflex stop) above upper
    collision_lower_torque_nm: tuple[float, ...] = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
    collision_upper_torque_nm: tuple[float, ...] = (40.0, 40.0, 36.0, 36.0, 32.0, 28.0, 24.0)
    collision_lower_force_n: tuple[float, ...] = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)  # N, N, N, Nm x3
    collision_upper_force_n: tuple[float, ...] = (40.0, 40.0, 40.0, 50.0, 50.0, 50.0)
    joint_margin_rad: float = 0.05  # stop this close to a joint limit
    workspace_min_m: tuple[float, float, float] = (0.15, -0.45, 0.0)  # TCP box, base frame
    workspace_max_m: tuple[float, float, float] = (0.85, 0.45, 0.75)
    max_ee_speed_m_per_s: float = 0.8  # TCP linear speed above which the loop stops
    torque_limit_nm: tuple[float, ...] = FRANKA_TORQUE_LIMIT_NM
    torque_rate_limit_nm_per_tick: float = 1.0  # Franka: 1000 Nm/s
    home_speed_rad_per_s: float = 0.4  # joint speed of the move to the episode's start
    # emulate the reflexes the protocol simulator lacks; None: on for a loopback address only
    emulate_reflexes: bool | None = None

    def __post_init__(self) -> None:
        if self.robot_model not in JOINT_LIMITS_RAD:
            raise ValueError(
                f"robot_model must be one of {sorted(JOINT_LIMITS_RAD)}, got {self.robot_model!r}"
            )
        lo, hi = np.asarray(self.workspace_min_m), np.asarray(self.workspace_max_m)
        if not np.all(lo < hi):
            raise ValueError(f"workspace_min_m {self.workspace_min_m} must be below workspace_max_m")
        if not self.max_ee_speed_m_per_s > 0:
            raise ValueError(f"max_ee_speed_m_per_s must be > 0, got {self.max_ee_speed_m_per_s}")

    def describe(self, robot_ip: str, emulate: bool) -> str:
        """The lines printed before motion."""
        lo, hi = JOINT_LIMITS_RAD[self.robot_model]

        def f(v: tuple[float, ...]) -> str:
            return "[" + ", ".join(f"{x:g}" for x in v) + "]"

        return "\n".join(
            [
                f"franka {self.robot_model} at {robot_ip}: torque control at 1 kHz, gravity by the robot",
                f"  collision torque thresholds [Nm]: lower {f(self.collision_lower_torque_nm)}, "
                f"upper {f(self.collision_upper_torque_nm)}",
                f"  collision force thresholds [N, Nm]: lower {f(self.collision_lower_force_n)}, "
                f"upper {f(self.collision_upper_force_n)}",
                f"  joint limits [rad]: {f(lo)} .. {f(hi)}, stop within {self.joint_margin_rad:g} rad",
                f"  workspace box [m]: {f(self.workspace_min_m)} .. {f(self.workspace_max_m)}",
                f"  max EE speed: {self.max_ee_speed_m_per_s:g} m/s",
                f"  torque limit [Nm]: {f(self.torque_limit_nm)}, "
                f"rate {self.torque_rate_limit_nm_per_tick:g} Nm/ms",
                f"  emulated reflexes (missed cycles >= {LIBFRANKA_MAX_MISSED_IN_A_ROW} in a row): "
                f"{'on' if emulate else 'off (the robot has its own)'}; torque rate and range: the "
                "final limiter, always",
            ]
        )


# --- exchange buffers between the two sides -------------------------------------------------------


class CommandSlot:
    """The action row for the loop. Single writer: the env side (``put``); the loop takes a row
    when ``seq`` changes. A 7-float copy is one C call under the GIL, so a row is never torn."""

    def __init__(self) -> None:
        self.row = np.zeros(7)
        self.seq = 0

    def put(self, row: np.ndarray) -> int:
        self.row[:] = row
        self.seq += 1  # after the row: the loop acts on the change of seq
        return self.seq


# snapshot layout
_SN_T, _SN_Q, _SN_DQ, _SN_POS, _SN_ROT = 1, slice(2, 9), slice(9, 16), slice(16, 19), slice(19, 28)
_SN_W, _SN_J, _SN_M, _SN_C = slice(28, 34), slice(34, 76), slice(76, 125), slice(125, 132)
_SN_SIZE = 132


class StateSnapshot:
    """The latest robot state for the env side. Single writer: the loop (``publish``), under a
    sequence lock (odd while writing); ``read`` copies into a RobotState and retries a torn read."""

    def __init__(self) -> None:
        self.buf = np.zeros(_SN_SIZE)
        self._copy = np.zeros(_SN_SIZE)

    def publish(self, s: RobotState) -> None:
        b = self.buf
        b[0] += 1.0
        b[_SN_T] = s.time_s
        b[_SN_Q] = s.q_rad
        b[_SN_DQ] = s.dq_rad_per_s
        b[_SN_POS] = s.tcp_pos_base_m
        b[_SN_ROT] = s.tcp_rot_base.ravel()
        b[_SN_W] = s.wrench_base_n
        b[_SN_J] = s.jac_base.ravel()
        b[_SN_M] = s.mass_matrix.ravel()
        b[_SN_C] = s.coriolis_nm
        b[0] += 1.0

    def read(self, out: RobotState) -> RobotState:
        b, c = self.buf, self._copy
        for _ in range(1000):
            s0 = b[0]
            if s0 % 2.0 == 0.0:
                np.copyto(c, b)
                if b[0] == s0:
                    break
            time.sleep(0)
        out.time_s = float(c[_SN_T])
        out.q_rad[:] = c[_SN_Q]
        out.dq_rad_per_s[:] = c[_SN_DQ]
        out.tcp_pos_base_m[:] = c[_SN_POS]
        out.tcp_rot_base[:] = c[_SN_ROT].reshape(3, 3)
        out.wrench_base_n[:] = c[_SN_W]
        out.jac_base[:] = c[_SN_J].reshape(6, 7)
        out.mass_matrix[:] = c[_SN_M].reshape(7, 7)
        out.coriolis_nm[:] = c[_SN_C]
        out.gravity_nm[:] = 0.0
        return out


# sample columns (SampleRing)
SAMPLE_FIELDS: dict[str, slice] = {
    "time_s": slice(0, 1),  # robot time since the episode started [s]
    "robot_dt_s": slice(1, 2),  # robot time since the previous cycle (libfranka's dt) [s]
    "wall_period_s": slice(2, 3),  # wall time between this readOnce and the previous one [s]
    "compute_s": slice(3, 4),  # wall time from readOnce returning to writeOnce [s]
    "missed_cycles": slice(4, 5),  # cycles missed before this one (dt / 1 ms - 1)
    "law": slice(5, 6),  # LAW_IDS
    "row_seq": slice(6, 7),  # the CommandSlot row the law follows
    "torque_nm": slice(7, 14),  # sent (after the loop's saturation and rate limit)
    "law_torque_nm": slice(14, 21),  # what the law computed
    "stiffness_n_per_m": slice(21, 24),  # applied K (adaptor: K_final)
    "damping_ns_per_m": slice(24, 27),
    "coach_stiffness_n_per_m": slice(27, 30),  # adaptor: the coach's advice, clamped
    "wrench_n": slice(30, 36),
    "ee_pos_m": slice(36, 39),
    "target_pos_m": slice(39, 42),
    "alpha": slice(42, 45),
    "ee_speed_m_per_s": slice(45, 46),
}
SAMPLE_WIDTH = 46
LAW_IDS = {"hold": 0.0, "home": 1.0, "baseline": 2.0, "adaptor": 3.0, "direct": 4.0}


class SampleRing:
    """A bounded single-producer single-consumer queue of 1 kHz samples (rows of SAMPLE_WIDTH).

    The loop writes a row into ``scratch`` and ``push``es it; when the ring is full it drops the
    sample and counts it (``dropped``) instead of waiting. The recorder ``drain``s what is there.
    """

    def __init__(self, capacity: int = 8192) -> None:
        self.data = np.zeros((capacity, SAMPLE_WIDTH))
        self.capacity = capacity
        self.head = 0  # written by the producer only
        self.tail = 0  # written by the consumer only
        self.dropped = 0
        self.scratch = np.zeros(SAMPLE_WIDTH)

    def push(self) -> None:
        if self.head - self.tail >= self.capacity:
            self.dropped += 1
            return
        self.data[self.head % self.capacity] = self.scratch
        self.head += 1  # after the row: the consumer reads up to head

    def drain(self) -> np.ndarray:
        head, tail, cap = self.head, self.tail, self.capacity
        if head == tail:
            return np.zeros((0, SAMPLE_WIDTH))
        idx = np.arange(tail, head) % cap
        out = self.data[idx].copy()
        self.tail = head
        return out


class Recorder(threading.Thread):
    """Drains the ring every ``period_s`` into per-episode blocks and feeds the 1 kHz force
    monitor; the env side reads ``samples()`` at the end of an episode."""

    def __init__(self, ring: SampleRing, period_s: float = 0.02) -> None:
        super().__init__(name="franka-recorder", daemon=True)
        self.ring = ring
        self.period_s = period_s
        self._blocks: list[np.ndarray] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.on_block: Callable[[np.ndarray], None] | None = None

    def run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.flush()

    def flush(self) -> None:
        """Drain what the ring holds now (also called by the env side at an episode's end)."""
        with self._lock:  # the recorder thread and the env side may both flush
            block = self.ring.drain()
            if len(block):
                self._blocks.append(block)
                if self.on_block is not None:
                    self.on_block(block)

    def take(self) -> np.ndarray:
        """Everything recorded since the last ``take`` (the env side, at an episode's end)."""
        self.flush()
        with self._lock:
            blocks, self._blocks = self._blocks, []
        return np.concatenate(blocks) if blocks else np.zeros((0, SAMPLE_WIDTH))

    def stop(self) -> None:
        self._stop.set()


def column(samples: np.ndarray, name: str) -> np.ndarray:
    """One named field of recorded samples ((n,) or (n, k))."""
    sl = SAMPLE_FIELDS[name]
    col = samples[:, sl]
    return col[:, 0] if sl.stop - sl.start == 1 else col


def tick_stats(samples: np.ndarray) -> dict[str, Any]:
    """Per-episode tick statistics: period p50/p99/max in robot time and wall time [ms], compute
    time per tick, missed cycles (total, the longest run in a row), samples."""
    if len(samples) < 2:
        return {"samples": len(samples)}
    dt = column(samples, "robot_dt_s")[1:] * 1e3
    wall = column(samples, "wall_period_s")[1:] * 1e3
    comp = column(samples, "compute_s") * 1e3
    missed = column(samples, "missed_cycles")[1:]
    span_s = float(column(samples, "time_s")[-1] - column(samples, "time_s")[0])
    wall_span_s = float(np.sum(wall) / 1e3)

    def pct(x: np.ndarray) -> dict[str, float]:
        return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}

    return {
        "samples": len(samples),
        "robot_period_ms": pct(dt),
        "wall_period_ms": pct(wall),
        "compute_ms": pct(comp),
        "missed_cycles": int(missed.sum()),
        "max_missed_in_a_row": int(missed.max()),
        "wall_rate_hz": float(len(wall) / wall_span_s) if wall_span_s > 0 else None,
        "robot_time_s": span_s,
    }


# --- wrench sources ---------------------------------------------------------------------------------


class WrenchSource(Protocol):
    """Where the loop gets the wrist wrench (external wrench on the EE, base frame) each tick."""

    def read(self, out: np.ndarray, franka_state: Any) -> None: ...


class RobotWrench:
    """The robot's own estimate ``O_F_ext_hat_K`` (external wrench on the stiffness frame, base frame)."""

    def read(self, out: np.ndarray, franka_state: Any) -> None:
        out[:] = franka_state.O_F_ext_hat_K


class HilWrench:
    """The protocol simulator's simulated wrist F/T sensor (``robots/hil.py``)."""

    def __init__(self, channel: hil.HilChannel) -> None:
        self.channel = channel

    def read(self, out: np.ndarray, franka_state: Any) -> None:
        self.channel.read_wrench(out)


# --- control laws (run in the loop thread once handed over) -------------------------------------------


class Law:
    """A torque law for the loop: ``on_row`` when a new action row arrives, ``tick`` each cycle.
    Built on the env side and handed to the loop with ``ControlLoop.set_law``; after that only the
    loop calls it."""

    name = "hold"
    stiffness = np.zeros(3)
    damping = np.zeros(3)
    coach_stiffness = np.zeros(3)
    alpha = np.ones(3)
    target = np.zeros(3)

    def on_row(self, s: RobotState, row: np.ndarray) -> None:
        """A new action row (7,) at the state ``s``."""

    def tick(self, s: RobotState) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


# libfranka's joint impedance example gains (examples/joint_impedance_control.cpp)
HOME_STIFFNESS_NM_PER_RAD = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
HOME_DAMPING_NMS_PER_RAD = np.array([50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0])


class HomeLaw(Law):
    """Joint-space move from where the arm is to ``goal_q_rad`` along a smooth (cosine) profile at
    most ``speed_rad_per_s`` per joint, then hold there. ``done`` once settled at the goal."""

    name = "home"

    def __init__(self, start_q_rad: np.ndarray, goal_q_rad: np.ndarray, speed_rad_per_s: float) -> None:
        self.start = np.array(start_q_rad, dtype=np.float64)
        self.goal = np.array(goal_q_rad, dtype=np.float64)
        dist = float(np.max(np.abs(self.goal - self.start)))
        # a cosine profile peaks at pi/2 times its mean speed
        self.duration_s = max(0.05, math.pi / 2 * dist / speed_rad_per_s)
        # its own clock (cycles it ran): the env side restarts the episode clock while this holds
        self.ticks = 0
        self.done = False
        self._qd = self.start.copy()

    def tick(self, s: RobotState) -> np.ndarray:
        self.ticks += 1
        u = min(1.0, self.ticks * CYCLE_S / self.duration_s)
        w = 0.5 - 0.5 * math.cos(math.pi * u)
        qd = self._qd
        np.subtract(self.goal, self.start, out=qd)
        qd *= w
        qd += self.start
        tau = HOME_STIFFNESS_NM_PER_RAD * (qd - s.q_rad) - HOME_DAMPING_NMS_PER_RAD * s.dq_rad_per_s
        tau += s.coriolis_nm
        if u >= 1.0 and not self.done:
            self.done = bool(
                np.max(np.abs(s.q_rad - self.goal)) < 0.01 and np.max(np.abs(s.dq_rad_per_s)) < 0.02
            )
        return tau


class BaselineLaw(Law):
    """Stage baseline: the stiff fixed Cartesian impedance our MuJoCo scenes run (serl's Franka
    defaults, ``envs.mujoco.scene.BaselineGains``), the target "measured pose + row" per env step."""

    name = "baseline"

    def __init__(self, state: RobotState, gains: Gains) -> None:
        self.controller = ImpedanceController()
        self.controller.reset(state)
        self.gains = gains
        self.pos = state.tcp_pos_base_m.copy()
        self.rot = state.tcp_rot_base.copy()
        self.stiffness = gains.stiffness_n_per_m
        self.damping = gains.damping_ns_per_m
        self.target = self.pos

    def on_row(self, s: RobotState, row: np.ndarray) -> None:
        self.pos, self.rot = row_to_target(s.tcp_pos_base_m, s.tcp_rot_base, row)
        self.target = self.pos

    def tick(self, s: RobotState) -> np.ndarray:
        self.controller.prepare(s)
        return self.controller.compute(s, self.pos, self.rot, self.gains)


class AdaptorLaw(Law):
    """Stage adaptor: ``Adaptor.tick`` every cycle; at each new row ``on_env_step`` (collect coach
    advice, schedule the next request: the coach runs in its own thread) and ``set_action``."""

    name = "adaptor"

    def __init__(self, adaptor: Any, make_input: Callable[[RobotState], Any]) -> None:
        self.adaptor = adaptor
        self._make_input = make_input
        self._state: RobotState | None = None

    def _input(self) -> Any:
        assert self._state is not None
        return self._make_input(self._state)

    def on_row(self, s: RobotState, row: np.ndarray) -> None:
        self._state = s
        self.adaptor.on_env_step(s.time_s, self._input)
        self.adaptor.set_action(s, row)

    def tick(self, s: RobotState) -> np.ndarray:
        a = self.adaptor
        tau = a.tick(s)
        self.stiffness = a.k_final
        self.damping = a.gains.damping_ns_per_m
        self.coach_stiffness = a.coach_stiffness_n_per_m
        self.alpha = a.alpha
        self.target = a.target_pos_base_m
        return tau


class DirectLaw(Law):
    """Torques computed on the env side (the Env protocol's ``apply``), sent at the next cycle."""

    name = "direct"

    def __init__(self) -> None:
        self.torque = np.zeros(7)

    def tick(self, s: RobotState) -> np.ndarray:
        return self.torque


class _ZeroLaw(DirectLaw):
    """Zero torque (the robot compensates gravity) for the loop's first cycles, before the env
    side hands it the hold at the measured pose."""

    name = "hold"


# --- the loop -------------------------------------------------------------------------------------


class ControlLoop(threading.Thread):
    """The 1 kHz torque loop. Runs from ``start()`` until ``request_stop()`` or a stop reason."""

    def __init__(
        self,
        robot: Any,
        model: Any,
        torques_cls: Any,
        control_exceptions: tuple[type[BaseException], ...],
        safety: FrankaSafetyConfig,
        wrench: WrenchSource,
        emulate_reflexes: bool,
        ring: SampleRing,
    ) -> None:
        super().__init__(name="franka-1khz", daemon=True)
        self.robot, self.model, self.Torques = robot, model, torques_cls
        self._control_exceptions = control_exceptions
        self.safety = safety
        self.wrench = wrench
        self.emulate = emulate_reflexes
        self.ring = ring
        self.slot = CommandSlot()
        self.snapshot = StateSnapshot()
        self.law: Law = _ZeroLaw()  # zero torque until the first hold law: the robot holds gravity
        self.state = RobotState.zeros(7)
        self.t0_s = 0.0  # robot time at which the episode's clock starts (set by the env side)
        self.ticks = 0
        self.row_seen = 0
        self.row_tick = 0  # tick at which the current row was taken
        self.error: str | None = None  # one line: why the loop stopped on its own
        self.rate_limited_ticks = 0  # ticks where the final limiter changed the law's torque
        self._stop_requested = False
        self.started_event = threading.Event()
        self.finished_event = threading.Event()
        lo, hi = JOINT_LIMITS_RAD[safety.robot_model]
        self._q_lo = np.asarray(lo) + safety.joint_margin_rad
        self._q_hi = np.asarray(hi) - safety.joint_margin_rad
        self._box_lo = np.asarray(safety.workspace_min_m)
        self._box_hi = np.asarray(safety.workspace_max_m)
        self._tau_lim = np.asarray(safety.torque_limit_nm, dtype=np.float64)
        self._rate = float(safety.torque_rate_limit_nm_per_tick)
        self._tau_prev = np.zeros(7)
        self._tau = np.zeros(7)
        self._dtau = np.zeros(7)
        self._speed = 0.0  # TCP speed [m/s] of the last checked tick (_check)
        self._v = np.zeros(3)

    # env side
    def set_law(self, law: Law) -> None:
        """Hand ``law`` to the loop (a reference swap: the loop uses it from its next tick)."""
        self.law = law

    def request_stop(self) -> None:
        self._stop_requested = True

    # loop side
    def _fill(self, st: Any) -> None:
        s, m = self.state, self.model
        s.q_rad[:] = st.q
        s.dq_rad_per_s[:] = st.dq
        pose = np.asarray(st.O_T_EE).reshape(4, 4, order="F")
        s.tcp_pos_base_m[:] = pose[:3, 3]
        s.tcp_rot_base[:] = pose[:3, :3]
        # libfranka's matrices are flat column-major: (7, 6) row-major is the transpose of J
        s.jac_base[:] = np.reshape(m.zero_jacobian(st), (7, 6)).T
        s.mass_matrix[:] = np.reshape(m.mass(st), (7, 7)).T
        s.coriolis_nm[:] = m.coriolis(st)
        s.gravity_nm[:] = 0.0  # the robot compensates gravity itself
        self.wrench.read(s.wrench_base_n, st)
        s.time_s = st.time.to_sec() - self.t0_s

    def _check(self, s: RobotState, tau_law: np.ndarray, law: Law) -> str | None:
        """A safety stop reason for this tick (None: go on). The workspace box binds the stage's
        motion, not the joint-space hold and the move to the start pose: an arm left outside the
        box must be able to come back."""
        q = s.q_rad
        if np.any(q < self._q_lo) or np.any(q > self._q_hi):
            j = int(np.argmax(np.maximum(self._q_lo - q, q - self._q_hi)))
            return (
                f"safety stop: joint {j + 1} at {q[j]:.3f} rad within "
                f"{self.safety.joint_margin_rad:g} rad of its limit"
            )
        p = s.tcp_pos_base_m
        if law.name not in ("hold", "home") and (np.any(p < self._box_lo) or np.any(p > self._box_hi)):
            return f"safety stop: TCP at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m left the workspace box"
        np.dot(s.jac_base[:3], s.dq_rad_per_s, out=self._v)
        self._speed = speed = math.sqrt(float(self._v @ self._v))
        if speed > self.safety.max_ee_speed_m_per_s:
            return f"safety stop: TCP speed {speed:.2f} m/s above {self.safety.max_ee_speed_m_per_s:g} m/s"
        if not np.all(np.isfinite(tau_law)):
            return "safety stop: the control law returned a non-finite torque"
        return None

    def run(self) -> None:
        ring, scr, F = self.ring, self.ring.scratch, SAMPLE_FIELDS
        try:
            ctrl = self.robot.start_torque_control()
        except self._control_exceptions as err:
            self.error = _one_line(f"{type(err).__name__}: {err}")
            self.finished_event.set()
            return
        self.started_event.set()
        t_prev = time.perf_counter()
        missed_in_a_row_limit = LIBFRANKA_MAX_MISSED_IN_A_ROW
        first = True
        try:
            while True:
                st, dt = ctrl.readOnce()
                t_read = time.perf_counter()
                dt_s = dt.to_sec()
                missed = 0 if first else max(0, round(dt_s / CYCLE_S) - 1)
                s = self.state
                self._fill(st)
                if first:
                    self._tau_prev[:] = st.tau_J_d  # the limiter starts from what the robot last got
                    first = False
                stop_reason = None
                if self.emulate and missed >= missed_in_a_row_limit:
                    stop_reason = (
                        f"communication_constraints_violation (emulated): {missed} cycles missed in a row"
                    )
                law = self.law
                if self.slot.seq != self.row_seen:
                    self.row_seen = self.slot.seq
                    self.row_tick = self.ticks
                    law.on_row(s, self.slot.row)
                tau_law = law.tick(s)
                if stop_reason is None:
                    stop_reason = self._check(s, tau_law, law)
                # final saturation and rate limit (libfranka's limitRate); counted when it acts
                tau, dtau = self._tau, self._dtau
                if stop_reason is None:
                    np.subtract(tau_law, self._tau_prev, out=dtau)
                    np.clip(dtau, -self._rate, self._rate, out=dtau)
                    np.add(self._tau_prev, dtau, out=tau)
                    np.clip(tau, -self._tau_lim, self._tau_lim, out=tau)
                    # the limiter acted (a torque step the robot's discontinuity / range reflexes
                    # would reject never reaches writeOnce: it is clipped here, in both modes)
                    np.subtract(tau, tau_law, out=dtau)
                    if np.abs(dtau, out=dtau).max() > 1e-9:
                        self.rate_limited_ticks += 1
                else:
                    tau[:] = self._tau_prev  # stop on the last torque sent (no jump)
                finish = stop_reason is not None or self._stop_requested
                cmd = self.Torques(tau.tolist())
                if finish:
                    cmd.motion_finished = True
                ctrl.writeOnce(cmd)
                t_done = time.perf_counter()
                self._tau_prev[:] = tau
                self.snapshot.publish(s)
                # the sample
                scr[F["time_s"]] = s.time_s
                scr[F["robot_dt_s"]] = dt_s
                scr[F["wall_period_s"]] = t_read - t_prev
                scr[F["compute_s"]] = t_done - t_read
                scr[F["missed_cycles"]] = missed
                scr[F["law"]] = LAW_IDS[law.name]
                scr[F["row_seq"]] = self.row_seen
                scr[F["torque_nm"]] = tau
                scr[F["law_torque_nm"]] = tau_law
                scr[F["stiffness_n_per_m"]] = law.stiffness
                scr[F["damping_ns_per_m"]] = law.damping
                scr[F["coach_stiffness_n_per_m"]] = law.coach_stiffness
                scr[F["wrench_n"]] = s.wrench_base_n
                scr[F["ee_pos_m"]] = s.tcp_pos_base_m
                scr[F["target_pos_m"]] = law.target
                scr[F["alpha"]] = law.alpha
                scr[F["ee_speed_m_per_s"]] = self._speed  # computed by _check this tick
                ring.push()
                t_prev = t_read
                self.ticks += 1
                if finish:
                    if stop_reason is not None:
                        self.error = stop_reason
                    break
        except self._control_exceptions as err:  # the robot's reflex or a network failure
            self.error = _one_line(f"{type(err).__name__}: {err}")
        except Exception as err:  # a bug in a law: stop, and say what (the env side raises it)
            self.error = _one_line(f"control loop failed: {type(err).__name__}: {err}")
            with contextlib.suppress(Exception):
                self.robot.stop()
        finally:
            self.finished_event.set()


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# --- the Franka Hand, in its own process --------------------------------------------------------------

# shared fields of the hand process (float64): written by the env side / by the hand process
_H_TARGET, _H_SEQ = 0, 1  # env side: -1 open / +1 closed, a counter per command
_H_WIDTH, _H_DONE, _H_ERROR = 2, 3, 4  # hand process: opening [m], last command done, 1 = failed
_H_SIZE = 5


def _hand_worker(robot_ip: str, shared: Any, stop: Any, speed_m_per_s: float, force_n: float) -> None:
    """The hand process: pylibfranka's ``Gripper`` calls block (and keep the GIL) for the whole
    motion (measured: 0.69 s for a 6 cm move), so they cannot share a process with the 1 kHz loop."""
    import pylibfranka as pf

    try:
        g = pf.Gripper(robot_ip)
        max_width = g.read_once().max_width
        shared[_H_WIDTH] = g.read_once().width
        seen = 0
        while not stop.is_set():
            seq = int(shared[_H_SEQ])
            if seq != seen:
                seen = seq
                if shared[_H_TARGET] > 0:  # close on whatever is between the fingers (0-8 cm)
                    g.grasp(0.0, speed_m_per_s, force_n, 0.08, 0.08)
                else:
                    g.move(max_width, speed_m_per_s)
                shared[_H_DONE] = float(seen)
            shared[_H_WIDTH] = g.read_once().width
            time.sleep(0.02)
    except Exception:  # the hand failed or is absent: the env reports it, the arm goes on
        shared[_H_ERROR] = 1.0


class FrankaHand:
    """The Franka Hand driven from the policy's gripper channel (-1 open .. +1 closed), in a
    process of its own (``_hand_worker``); ``command`` never blocks: it sends a change of state."""

    def __init__(self, robot_ip: str, speed_m_per_s: float = 0.1, force_n: float = 20.0) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # a fresh interpreter: no threads or sockets inherited
        self.shared = ctx.Array("d", _H_SIZE, lock=False)
        self.shared[_H_TARGET] = 0.0  # unknown: the first command always goes out
        self.shared[_H_WIDTH] = math.nan
        self._stop = ctx.Event()
        self.proc = ctx.Process(
            target=_hand_worker,
            args=(robot_ip, self.shared, self._stop, speed_m_per_s, force_n),
            name="franka-hand",
            daemon=True,
        )
        self.proc.start()
        self.commands = 0

    def command(self, gripper: float) -> None:
        """Open (< 0) or close (> 0) when that differs from the last command."""
        target = 1.0 if gripper > 0 else -1.0
        if target != self.shared[_H_TARGET]:
            self.shared[_H_TARGET] = target
            self.shared[_H_SEQ] += 1.0  # after the target: the hand process acts on this change
            self.commands += 1

    @property
    def width_m(self) -> float:
        """The fingers' opening [m] (NaN until the hand process has read it)."""
        return float(self.shared[_H_WIDTH])

    @property
    def failed(self) -> bool:
        return bool(self.shared[_H_ERROR])

    def settled(self) -> bool:
        """Whether the last command has been carried out (or the hand failed)."""
        return self.failed or int(self.shared[_H_DONE]) >= int(self.shared[_H_SEQ])

    def close(self) -> None:
        self._stop.set()
        self.proc.join(3.0)
        if self.proc.is_alive():
            self.proc.terminate()


# --- the env ----------------------------------------------------------------------------------------


@dataclass
class FrankaEnvConfig:
    """Connection and episode settings of the robot backend."""

    robot_ip: str
    task_id: str = "R2"
    safety: FrankaSafetyConfig = field(default_factory=FrankaSafetyConfig)
    confirm_user_stop: bool = False  # required for a robot address that is not loopback
    # None: the HIL side channel when the address is loopback (the protocol simulator), else none
    hil: bool | None = None
    home_q_rad: tuple[float, ...] = HOME_Q_RAD  # the episode's start on a robot (HIL: the seed's)
    settle_s: float = 0.2  # hold at the start pose before the episode clock starts
    home_timeout_s: float = 30.0  # wall seconds the move to the start may take
    step_timeout_s: float = 5.0  # wall seconds an env step may take before the loop counts as stalled
    gripper: bool = True  # drive the Franka Hand from the gripper channel (False: an arm without one)
    # cameras (robots/cameras.py parse_camera_spec): none | sim | realsense[:SERIAL|:FILE.db3] |
    # opencv:INDEX|PATH, each optionally @HZ; each runs in its own thread, render() reads the latest
    wrist_camera: str = "none"
    overview_camera: str = "none"
    camera_fit: str = "crop"  # crop (centred square) or pad (black bars) to 224x224


def _task_spec(task_id: str) -> TaskSpec:
    """The scene's task, without our MuJoCo arm's reference mass: that scale is the simulated
    Panda's (its Lambda along z reaches 25-29 kg near the table); on a robot the adaptor is never
    stiffer than the coach's advice."""
    if task_id == "R2":
        from compliantvla.envs.mujoco.r2_wipe import WipeBoard

        task = WipeBoard.task
    elif task_id == "R1":
        from compliantvla.envs.mujoco.r1_push import PushBox

        task = PushBox.task
    else:
        raise ValueError(f"the Franka backend runs R1 or R2, got {task_id!r}")
    return replace(task, reference_mass_kg=None)


class FrankaEnv:
    """The Env protocol (``envs/base.py``) on a Franka through pylibfranka.

    ``reset(seed)`` moves the arm to the episode's start (HIL: the simulator lays out the seed's
    scene and names its start pose) and holds it; ``step_baseline`` / ``step_adaptor`` hand one
    action row to the 1 kHz loop and return when it has run ``ticks_per_step`` cycles with it.
    The tick interface (``apply``/``tick``) drives the loop from the env side cycle by cycle
    (torques sent at the next cycle): it works, but every cycle the env side is late is a missed
    cycle, so episodes use ``run_robot_episode``, where the adaptor's tick runs in the loop.
    """

    def __init__(self, config: FrankaEnvConfig, log: Callable[[str], None] = print) -> None:
        cfg = self.config = config
        self._closed = True  # until the process state below is changed
        self.task = _task_spec(cfg.task_id)
        from compliantvla import kernels
        from compliantvla.envs.mujoco.scene import BaselineGains

        if kernels.use_compiled():  # the kernels' load (~0.7 s) before any 1 kHz loop runs: an
            kernels.warm_up()  # Adaptor built per episode would otherwise load them beside a live loop
        self.baseline_gains = BaselineGains()
        loopback = is_loopback(cfg.robot_ip)
        if not loopback and not cfg.confirm_user_stop:
            raise ValueError(
                f"{cfg.robot_ip} is not a loopback address: a real robot needs its user stop in "
                "reach; pass --confirm-user-stop to confirm it is"
            )
        try:
            import pylibfranka as pf
        except ImportError as err:
            raise ImportError(
                "the Franka backend needs pylibfranka: pip install 'compliantvla[franka]'", name="pylibfranka"
            ) from err
        self._pf = pf
        self.emulate = loopback if cfg.safety.emulate_reflexes is None else cfg.safety.emulate_reflexes
        use_hil = loopback if cfg.hil is None else cfg.hil
        self.channel: hil.HilChannel | None = None
        if use_hil:
            try:
                self.channel = hil.HilChannel(cfg.robot_ip)
            except FileNotFoundError as err:
                raise ConnectionError(
                    f"no robot-sim on {cfg.robot_ip} (its side channel is missing): start "
                    f"`compliantvla robot-sim --task {cfg.task_id} --hostname {cfg.robot_ip}` first"
                ) from err
        if self.channel is not None and not self._sim_task_ok():
            code = float(self.channel.buf[hil.TASK])
            served = next((t for t, c in hil.TASK_CODES.items() if c == code), "no task")
            self.channel.close()
            raise ValueError(f"the robot-sim on {cfg.robot_ip} serves {served}, not {cfg.task_id}")
        log(cfg.safety.describe(cfg.robot_ip, self.emulate))
        rt = pf.RealtimeConfig.kIgnore if loopback else pf.RealtimeConfig.kEnforce
        try:
            self.robot = pf.Robot(cfg.robot_ip, rt)
        except (pf.NetworkException, pf.FrankaException, RuntimeError) as err:
            raise ConnectionError(f"cannot connect to the robot at {cfg.robot_ip}: {_one_line(err)}") from err
        s = cfg.safety
        self.robot.set_collision_behavior(
            list(s.collision_lower_torque_nm),
            list(s.collision_upper_torque_nm),
            list(s.collision_lower_force_n),
            list(s.collision_upper_force_n),
        )
        self.model = self.robot.load_model()
        # the camera threads start before the loop (a missing camera fails before any motion)
        self.cameras: dict[str, Camera] = open_cameras(
            {"wrist": cfg.wrist_camera, "overview": cfg.overview_camera}, cfg.robot_ip, cfg.camera_fit
        )
        self._frame_ages = {name: FrameAgeLog() for name in self.cameras}
        self.hand = FrankaHand(cfg.robot_ip) if cfg.gripper else None
        self.ring = SampleRing()
        self.recorder = Recorder(self.ring)
        self.recorder.start()
        self._exceptions = (
            pf.ControlException,
            pf.NetworkException,
            pf.CommandException,
            pf.RealtimeException,
        )
        self.loop: ControlLoop | None = None
        self._state = RobotState.zeros(7)
        self.step_count = 0
        self.stage_law: Law | None = None
        # A full collection holds the GIL for tens of ms (measured: 30 ms with MuJoCo and numpy
        # loaded, 16 missed cycles): the loop cannot run meanwhile. So everything alive now goes
        # to the permanent generation, automatic collections stay off while the loop runs, and
        # ``reset`` collects only what was created since (``gc_ms`` in ``last_gc_ms``).
        self._gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self.last_gc_ms = 0.0
        # pylibfranka's readOnce keeps the GIL while it waits for the robot's next state (measured:
        # a sleeping thread of this process then wakes every 5.9 ms, the default switch interval),
        # so the other threads (env side, coach, recorder) run only when the loop thread is forced
        # to hand the GIL over. A short switch interval makes those hand-overs short and frequent:
        # the loop loses at most ~0.2 ms per cycle, the env side is not starved.
        self._switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(LOOP_SWITCH_INTERVAL_S)
        self._closed = False
        try:
            self._start_loop()
        except BaseException:
            self.close()  # the process's GC and switch interval as they were, the hand stopped
            raise

    # --- loop management -----------------------------------------------------------------------

    def _start_loop(self) -> None:
        cfg = self.config
        wrench: WrenchSource = HilWrench(self.channel) if self.channel is not None else RobotWrench()
        self.loop = ControlLoop(
            self.robot,
            self.model,
            self._pf.Torques,
            self._exceptions,
            cfg.safety,
            wrench,
            self.emulate,
            self.ring,
        )
        self.loop.start()
        deadline = time.monotonic() + 5.0
        while not self.loop.started_event.is_set():
            self._raise_if_stopped()
            if time.monotonic() > deadline:
                raise ConnectionError(f"torque control did not start on {cfg.robot_ip}")
            time.sleep(0.001)
        self._wait_ticks(2)
        s = self.robot_state()
        self.loop.set_law(HomeLaw(s.q_rad, s.q_rad, cfg.safety.home_speed_rad_per_s))  # hold here

    def _raise_if_stopped(self) -> None:
        loop = self.loop
        if loop is not None and loop.finished_event.is_set():
            raise FrankaError(loop.error or "the control loop ended")

    def _wait_ticks(self, n: int, since: int | None = None) -> None:
        """Wait (polling, 0.5 ms sleeps: the loop never waits on us) until ``n`` cycles passed."""
        loop = self.loop
        assert loop is not None
        start = loop.ticks if since is None else since
        deadline = time.monotonic() + self.config.step_timeout_s + n * CYCLE_S * 4
        while loop.ticks - start < n:
            if loop.finished_event.is_set():
                raise FrankaError(loop.error or "the control loop ended")
            if time.monotonic() > deadline:
                raise FrankaError(f"the control loop stalled ({loop.ticks - start} of {n} cycles)")
            # each wake-up costs a GIL hand-over from the loop: sleep most of what is left at once
            left = n - (loop.ticks - start)
            time.sleep(max(0.0003, 0.8 * left * CYCLE_S))

    def recover(self) -> None:
        """libfranka's ``automatic_error_recovery`` after a stop, then a fresh loop holding the pose."""
        if self.loop is not None and not self.loop.finished_event.is_set():
            self.loop.request_stop()
            self.loop.finished_event.wait(2.0)
        self.robot.automatic_error_recovery()
        self.recorder.take()
        self._start_loop()

    # --- Env protocol --------------------------------------------------------------------------

    @property
    def ticks_per_step(self) -> int:
        return self.task.ticks_per_step

    def reset(self, seed: int) -> Observation:
        """Move to the start of episode ``seed`` and hold there; the episode clock starts at 0."""
        cfg, loop = self.config, self.loop
        assert loop is not None
        self._raise_if_stopped()
        t_gc = time.perf_counter()
        gc.collect()  # young objects only (the rest is frozen): a few ms, while the arm holds
        self.last_gc_ms = (time.perf_counter() - t_gc) * 1e3
        goal = np.asarray(cfg.home_q_rad, dtype=np.float64)
        ch = self.channel
        if ch is not None:
            req = ch.request_reset(seed)
            self._wait_channel(hil.RESET_ACK, req)
            goal = ch.snapshot()[hil.HOME_Q].copy()
        s = self.robot_state()
        home = HomeLaw(s.q_rad, goal, cfg.safety.home_speed_rad_per_s)
        loop.set_law(home)
        deadline = time.monotonic() + cfg.home_timeout_s
        while not home.done:
            self._raise_if_stopped()
            if time.monotonic() > deadline:
                raise FrankaError(f"the arm did not reach its start pose within {cfg.home_timeout_s:g} s")
            time.sleep(0.002)
        self._wait_ticks(round(cfg.settle_s / CYCLE_S))
        for cam in self.cameras.values():  # every camera delivers before the episode starts
            cam.wait_first_frame()
        for ages in self._frame_ages.values():
            ages.reset()
        if ch is not None:
            self._wait_channel(hil.START_ACK, ch.request_start())
        loop.t0_s = loop.t0_s + self.robot_state().time_s  # the episode clock starts now
        self._wait_ticks(2)
        self.recorder.take()  # samples of the move belong to no episode
        self.step_count = 0
        self.stage_law = None
        return self.observe()

    def _wait_channel(self, ack_index: int, req: int) -> None:
        assert self.channel is not None
        deadline = time.monotonic() + 5.0
        while int(self.channel.buf[ack_index]) < req:
            self._raise_if_stopped()
            if time.monotonic() > deadline:
                raise ConnectionError("robot-sim did not answer on its side channel")
            time.sleep(0.001)

    def begin(self, law: Law) -> None:
        """Hand the stage's law to the loop (it holds the current pose until the first row)."""
        assert self.loop is not None
        self.stage_law = law
        self.loop.set_law(law)

    def step_row(self, action: np.ndarray) -> None:
        """One env step: the row to the loop, back when it ran ``ticks_per_step`` cycles with it."""
        loop = self.loop
        assert loop is not None and self.stage_law is not None
        seq = loop.slot.put(np.asarray(action, dtype=np.float64))
        if self.hand is not None:
            self.hand.command(float(action[6]))
        deadline = time.monotonic() + self.config.step_timeout_s
        while loop.row_seen != seq:
            if loop.finished_event.is_set():
                raise FrankaError(loop.error or "the control loop ended")
            if time.monotonic() > deadline:
                raise FrankaError("the control loop did not take the row")
            time.sleep(0.0002)
        self._wait_ticks(self.ticks_per_step, since=loop.row_tick)
        self.step_count += 1

    def step_baseline(self, action: np.ndarray) -> np.ndarray:
        """One env step with the stiff baseline impedance; returns that step's (ticks, 6) wrenches."""
        if not isinstance(self.stage_law, BaselineLaw):
            self.begin(BaselineLaw(self.robot_state(), self.baseline_gains.gains()))
        self.recorder.flush()
        self.step_row(action)
        return self.recorder.take()[:, SAMPLE_FIELDS["wrench_n"]]

    def robot_state(self) -> RobotState:
        """The latest state the loop published (copied into one object, refreshed per call)."""
        assert self.loop is not None
        return self.loop.snapshot.read(self._state)

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None:
        """Torques [Nm] for the next cycle (the loop's final limiter still applies)."""
        assert self.loop is not None
        law = self.loop.law
        if not isinstance(law, DirectLaw):
            law = DirectLaw()
            law.torque[:] = torque_nm
            self.stage_law = law
            self.loop.set_law(law)
        law.torque[:] = torque_nm

    def tick(self) -> None:
        """Wait for the next cycle."""
        self._wait_ticks(1)

    def end_step(self) -> None:
        self.step_count += 1

    def observe(self, images: bool = False) -> Observation:
        s = self.robot_state()
        width = self.hand.width_m if self.hand is not None else math.nan
        width = 0.08 if not math.isfinite(width) else width  # no hand (yet): read as open
        fingers = np.array([width / 2, width / 2])
        return Observation.from_robot_state(
            s,
            step=self.step_count,
            time_s=s.time_s,
            instruction=self.task.instruction,
            gripper_opening_m=float(fingers.sum()),
            state=np.concatenate([s.tcp_pos_base_m, mat_to_rotvec(s.tcp_rot_base), fingers]),
            images=self.render() if images else {},
            privileged=self.privileged(),
        )

    def _sim_task_ok(self) -> bool:
        """Whether a side channel is there and its simulator runs this env's task."""
        ch = self.channel
        return ch is not None and float(ch.buf[hil.TASK]) == hil.TASK_CODES.get(self.task.task_id)

    def privileged(self) -> dict[str, Any]:
        """HIL only: the simulator's task state for the stand-in policies ({} on a robot)."""
        if self.channel is None or not self._sim_task_ok():
            return {}
        snap = self.channel.snapshot()
        if self.task.task_id == "R1":
            return {
                "box_pos": snap[hil.BOX_POS].copy(),
                "box_rot": snap[hil.BOX_ROT].reshape(3, 3).copy(),
                "box_half": np.array([0.06, 0.06, 0.05]),
                "target_xy": snap[hil.TARGET_XY].copy(),
                "table_z": 0.0,
            }
        return {
            "patch_xy": snap[hil.PATCH_XY].reshape(-1, 2).copy(),
            "cleaned": snap[hil.CLEANED] > 0.5,
            "board_top_z": float(snap[hil.BOARD_TOP_Z_M]),
            "eraser_half": np.array([0.03, 0.02, 0.01]),
        }

    def render(self) -> dict[str, np.ndarray]:
        """The latest ``wrist`` / ``overview`` frames (224x224 RGB uint8, upright) of the cameras
        configured ({} without): references to published frames, never waiting for a camera. Each
        read's frame age is recorded (``camera_stats``)."""
        out: dict[str, np.ndarray] = {}
        now = time.monotonic()
        for name, cam in self.cameras.items():
            frame = cam.latest()
            if frame is not None:
                out[name] = frame.image
                self._frame_ages[name].add(frame.age_s(now), cam.stale_after_s)
        return out

    def camera_error(self) -> str | None:
        """Why a camera stopped delivering (one line), or None while all deliver."""
        for name, cam in self.cameras.items():
            if cam.error is not None:
                return f"{name} camera: {cam.error}"
        return None

    def camera_stats(self) -> dict[str, Any]:
        """Per camera: its source, frames, measured rate, capture intervals, and the frame ages
        read this episode (p50/p99/max, stale reads)."""
        return {
            name: {**cam.stats(), **self._frame_ages[name].summary()} for name, cam in self.cameras.items()
        }

    def success(self) -> bool:
        """HIL: the simulator's judge (R1: the box within 2 cm of the target, upright; R2: >= 90 %
        of the mark cleaned); on a robot: never (the operator judges the episode)."""
        if not self._sim_task_ok():
            return False
        snap = self.channel.snapshot()  # type: ignore[union-attr]
        if self.task.task_id == "R1":
            return float(snap[hil.BOX_ERROR_M]) <= 0.02 and float(snap[hil.BOX_TILT_DEG]) < 25.0
        return float(snap[hil.CLEANED_FRACTION]) >= 0.9

    def failure(self) -> str | None:
        """The task's failure (HIL R1: the box tipped over 25 degrees), or why the loop stopped."""
        loop = self.loop
        if loop is not None and loop.finished_event.is_set():
            return loop.error
        if self.task.task_id == "R1" and self._sim_task_ok():
            tilt = float(self.channel.snapshot()[hil.BOX_TILT_DEG])  # type: ignore[union-attr]
            if tilt >= 25.0:
                return f"box tipped ({tilt:.0f} deg)"
        return None

    def task_metrics(self) -> dict[str, Any]:
        if not self._sim_task_ok():
            return {}
        snap = self.channel.snapshot()  # type: ignore[union-attr]
        if self.task.task_id == "R1":
            return {
                "box_error_m": float(snap[hil.BOX_ERROR_M]),
                "box_tilt_deg": float(snap[hil.BOX_TILT_DEG]),
            }
        return {"cleaned_fraction": float(snap[hil.CLEANED_FRACTION])}

    def proximity_m(self, direction_base: np.ndarray) -> float | np.ndarray:
        d = np.asarray(direction_base)
        return math.inf if d.ndim == 1 else np.full(d.shape[0], math.inf)

    def close(self) -> None:
        """Finish the motion (the robot holds in its idle mode) and release the connection."""
        if self._closed:
            return
        self._closed = True
        loop = self.loop
        if loop is not None and loop.is_alive():
            loop.request_stop()
            loop.finished_event.wait(2.0)
        self.recorder.stop()
        for cam in self.cameras.values():
            cam.close()
        if self.hand is not None:
            self.hand.close()
        if self.channel is not None:
            self.channel.close()
            self.channel = None
        # drop the connection now: the env and its loop may sit in a reference cycle that the
        # (frozen) collector would free late, and a robot-sim serves one client at a time
        if loop is not None:
            loop.robot = loop.model = None
        self.robot = self.model = None
        gc.unfreeze()
        if self._gc_was_enabled:
            gc.enable()
        sys.setswitchinterval(self._switch_interval_s)


# --- one episode with the loop running the stage's law ---------------------------------------------------


def run_robot_episode(
    env: FrankaEnv,
    policy: Any,
    stage: str,
    seed: int,
    coach: Any = None,
    config: Any = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray], np.ndarray]:
    """One episode on the robot path. Returns (record, env-rate trace, 1 kHz samples).

    The same rules as ``evaluation.protocol.run_episode``: the policy's chunks row by row
    (``ChunkExecutor``), the adaptor built from ``ProtocolConfig.adaptor.for_task``, both force
    monitors (env rate from the step's last sample, 1 kHz from every sample), success / the
    task's failure / the step limit. Here the stage's law runs in the 1 kHz loop; an env step
    hands it a row and waits for its cycles. A robot stop ends the episode as ``error`` with the
    stop's one-line reason. The garbage collector stays off and the GIL switch interval is short
    while the loop runs (``FrankaEnv``).
    """
    from compliantvla.adaptor import Adaptor
    from compliantvla.coach.base import CoachInput
    from compliantvla.evaluation.protocol import ProtocolConfig
    from compliantvla.formats import Outcome, Stage
    from compliantvla.policies.chunking import ChunkExecutor, ChunkingConfig
    from compliantvla.safety import ForceMonitor

    cfg = config or ProtocolConfig()
    task = env.task
    if cfg.impedance_range_n_per_m is not None:
        from compliantvla.formats import ImpedanceRange

        task = replace(task, impedance_range=ImpedanceRange(*cfg.impedance_range_n_per_m))
    max_steps = cfg.max_env_steps or task.max_env_steps
    env_mon = ForceMonitor(cfg.force_limit_n, cfg.consecutive_violations)
    phys_mon = ForceMonitor(cfg.force_limit_n, cfg.consecutive_violations)
    decisive = phys_mon if cfg.violation_rate == "physics" else env_mon
    wall0 = time.perf_counter()
    env.reset(seed)
    loop = env.loop
    assert loop is not None
    ticks0, limited0, dropped0 = loop.ticks, loop.rate_limited_ticks, env.ring.dropped
    hand0 = env.hand.commands if env.hand is not None else 0

    def on_block(block: np.ndarray) -> None:
        phys_mon.update_many(block[:, SAMPLE_FIELDS["wrench_n"]][:, :3])

    adaptor = None
    needs_images = bool(getattr(policy, "needs_images", False))
    # the coach's images: taken on this side once per env step (references to the latest frames),
    # so the loop thread, which builds the coach's input, never touches a camera
    coach_images = stage == Stage.ADAPTOR and bool(getattr(coach, "needs_images", False))
    frames: dict[str, dict[str, np.ndarray]] = {"latest": env.render() if coach_images else {}}
    if stage == Stage.ADAPTOR:
        adaptor = Adaptor(coach, task.impedance_range, cfg.adaptor.for_task(task))  # lockstep 0: real time
        gripper_state = {"closed": False}

        def make_input(s: RobotState) -> CoachInput:
            return CoachInput(
                time_s=s.time_s,
                instruction=task.instruction,
                wrench_base_n=s.wrench_base_n.copy(),
                ee_velocity_m_per_s=s.jac_base[:3] @ s.dq_rad_per_s,
                gripper_closed=gripper_state["closed"],
                commanded_motion_m=adaptor.commanded_motion_m.copy(),
                impedance_range=task.impedance_range,
                images=frames["latest"],
                extra={"motion_axis_role": task.motion_axis_role, "task_id": task.task_id},
            )

        s0 = RobotState.zeros(7)
        loop.snapshot.read(s0)
        adaptor.reset(s0, lambda: make_input(s0))
        law: Law = AdaptorLaw(adaptor, make_input)
    else:
        law = BaselineLaw(env.robot_state(), env.baseline_gains.gains())

    executor = ChunkExecutor(
        policy,
        ChunkingConfig(
            replan_steps=cfg.replan_steps, lookahead_steps=cfg.lookahead_steps, blend_steps=cfg.blend_steps
        ),
    )
    n = max_steps
    trace = {
        "time_s": np.zeros(n),
        "wrench_n": np.zeros((n, 6)),
        "stiffness_n_per_m": np.zeros((n, 3)),
        "damping_ns_per_m": np.zeros((n, 3)),
        "coach_stiffness_n_per_m": np.zeros((n, 3)),
        "alpha": np.ones((n, 3)),
        "ee_pos_m": np.zeros((n, 3)),
        "target_pos_m": np.zeros((n, 3)),
        "gripper": np.zeros(n),
        "phase": np.array([""] * n, dtype=object),
    }
    outcome, reason = Outcome.TIMEOUT, f"no success within {max_steps} env steps"
    steps = 0
    env.recorder.on_block = on_block
    try:
        executor.start(seed)
        env.begin(law)
        for step in range(max_steps):
            action = executor.next_action(lambda: env.observe(images=needs_images))
            if coach_images:
                frames["latest"] = env.render()  # a reference swap the loop thread reads
            env.step_row(action)
            if adaptor is not None:
                gripper_state["closed"] = bool(action[6] > 0)
            s = env.robot_state()
            env_mon.update(s.wrench_base_n[:3])
            steps = step + 1
            trace["time_s"][step] = s.time_s
            trace["wrench_n"][step] = s.wrench_base_n
            trace["stiffness_n_per_m"][step] = law.stiffness
            trace["damping_ns_per_m"][step] = law.damping
            trace["coach_stiffness_n_per_m"][step] = law.coach_stiffness
            trace["alpha"][step] = law.alpha
            trace["ee_pos_m"][step] = s.tcp_pos_base_m
            trace["target_pos_m"][step] = law.target
            trace["gripper"][step] = float(action[6])
            if adaptor is not None and adaptor.phase is not None:
                trace["phase"][step] = adaptor.phase.value
            if decisive.tripped:
                outcome = Outcome.FORCE_VIOLATION
                reason = (
                    f"|F| > {cfg.force_limit_n:.0f} N for {cfg.consecutive_violations} consecutive samples"
                )
                break
            camera_failed = env.camera_error()
            if camera_failed:
                outcome, reason = Outcome.ERROR, f"camera: {camera_failed}"
                break
            if env.success():
                outcome, reason = Outcome.SUCCESS, ""
                break
            fail = env.failure()
            if fail:
                outcome, reason = Outcome.TASK_FAILURE, fail
                break
    except FrankaError as err:
        outcome, reason = Outcome.ERROR, f"robot: {err}"
    except Exception as err:  # a policy failure ends the episode; the arm holds (next law: hold)
        outcome, reason = Outcome.ERROR, f"{type(err).__name__}: {_one_line(err)}"
    finally:
        if loop.is_alive() and not loop.finished_event.is_set():
            loop.set_law(
                HomeLaw(
                    env.robot_state().q_rad, env.robot_state().q_rad, env.config.safety.home_speed_rad_per_s
                )
            )
        chunk_stats = executor.summary(steps)
        executor.close()
        if adaptor is not None:
            adaptor.runner.finish(env.robot_state().time_s)
        samples = env.recorder.take()
        env.recorder.on_block = None
    for key, val in trace.items():
        trace[key] = val[:steps]
    record: dict[str, Any] = {
        "task": task.task_id,
        "stage": str(stage),
        "seed": int(seed),
        "outcome": outcome.value,
        "reason": reason,
        "backend": "franka",
        "robot_ip": env.config.robot_ip,
        "hil": env.channel is not None,
        "wrench_source": "robot-sim simulated F/T (contacts on the hand)"
        if env.channel is not None
        else "O_F_ext_hat_K",
        "peak_force_n": env_mon.peak_force_n.tolist(),
        "peak_force_physics_n": phys_mon.peak_force_n.tolist(),
        "violation_samples": env_mon.violation_samples,
        "violation_samples_physics": phys_mon.violation_samples,
        "force_violation_env": env_mon.tripped,
        "force_violation_physics": phys_mon.tripped,
        "violation_rate": cfg.violation_rate,
        "steps": steps,
        "wall_s": time.perf_counter() - wall0,
        "policy": getattr(policy, "name", type(policy).__name__),
        "coach": adaptor.coach.name if adaptor is not None else "none",
        "tick_stats": tick_stats(samples),
        "loop_ticks": loop.ticks - ticks0,
        "rate_limited_ticks": loop.rate_limited_ticks - limited0,
        "dropped_samples": env.ring.dropped - dropped0,
        "gc_before_episode_ms": env.last_gc_ms,
        "gripper_commands": env.hand.commands - hand0 if env.hand is not None else 0,
        "gripper_width_m": env.hand.width_m if env.hand is not None else None,
        "gripper_failed": env.hand.failed if env.hand is not None else None,
        "emulated_reflexes": env.emulate,
        "safety": asdict(env.config.safety),
        "task_metrics": env.task_metrics(),
        "cameras": env.camera_stats(),
        **chunk_stats,
    }
    if adaptor is not None:
        record["coach_stats"] = adaptor.runner.stats.as_dict()
        record["advice_log"] = [e.as_dict() for e in adaptor.runner.advice_log]
    return record, trace, samples
