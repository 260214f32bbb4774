"""The data contracts every part of compliantvla speaks: the ground floor of the package.

policies/, envs/, coach/, the adaptor and the evaluation import these from here and not from each
other. This module imports nothing from compliantvla but :mod:`compliantvla.rotations`.

Action layout (one row of a chunk), the LIBERO/openpi convention used by Pi0, OpenVLA-OFT and our
stand-ins:

    index  0   1   2   3    4    5    6
    name   dx  dy  dz  drx  dry  drz  gripper

- ``dx, dy, dz``: translation of the end effector (TCP) in the robot base frame, in units of
  ``POSITION_SCALE_M`` metres (robosuite OSC_POSE scaling: 1.0 -> 5 cm), clipped to [-1, 1].
- ``drx, dry, drz``: rotation as an axis-angle vector in the base frame, in units of
  ``ROTATION_SCALE_RAD`` radians (1.0 -> 0.5 rad), clipped to [-1, 1].
- ``gripper``: -1 open .. +1 closed.

Each row is relative to the end-effector pose measured when that row starts executing (as in
robosuite's OSC), so a compliant controller that lags does not accumulate target error:
:func:`row_to_target` is that rule, the one implementation of it.

Also here: the robot state a controller reads (:class:`RobotState`), what a policy sees
(:class:`Observation`), what a task is (:class:`TaskSpec`, :class:`ImpedanceRange`), the
evaluation's stage and outcome names, and every mode string a config accepts, each validated
against its set at construction (a typo raises instead of silently meaning the default).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from compliantvla.rotations import rotvec_to_mat

# --- action layout -------------------------------------------------------------------------------

ACTION_DIM = 7
POSITION_SCALE_M = 0.05
ROTATION_SCALE_RAD = 0.5


class PolicyError(RuntimeError):
    """A policy produced something we cannot execute (wrong shape, NaN, server failure)."""


@dataclass
class ActionChunk:
    """A (horizon, 7) block of actions from one policy query."""

    actions: np.ndarray
    latency_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.actions = validate_actions(self.actions)

    @property
    def horizon(self) -> int:
        """Number of rows."""
        return int(self.actions.shape[0])


def validate_actions(actions: Any) -> np.ndarray:
    """Return ``actions`` as a float64 (H, 7) array or raise PolicyError saying what is wrong."""
    arr = np.asarray(actions, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != ACTION_DIM or arr.shape[0] == 0:
        raise PolicyError(f"action chunk must have shape (horizon, {ACTION_DIM}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise PolicyError(f"non-finite action at row {bad[0]}, column {bad[1]}: {arr[bad[0], bad[1]]}")
    return arr


def row_deltas(row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One action row -> (translation [m] (3,), rotation vector [rad] (3,)), base frame.

    Columns 0-5 are clipped to [-1, 1] and scaled by ``POSITION_SCALE_M`` / ``ROTATION_SCALE_RAD``.
    """
    a = np.clip(np.asarray(row, dtype=np.float64), -1.0, 1.0)
    return POSITION_SCALE_M * a[:3], ROTATION_SCALE_RAD * a[3:6]


def row_to_target(pos_m: np.ndarray, rot: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Cartesian target of one action row from the TCP pose ``(pos_m, rot)`` it starts at.

    ``pos_m`` (3,) [m] and ``rot`` (3, 3) ``base_R_tcp`` are the measured pose; returns
    ``(pos_m + dp, exp(drv) @ rot)`` with ``(dp, drv) = row_deltas(row)`` (the rotation in the base
    frame, the OSC convention). Both users, the adaptor's default target (through
    ``deltas_to_target``, as it keeps the deltas) and the MuJoCo scenes' baseline controller, clip
    the row to [-1, 1] (so there is no option to skip it); the row is read as float64 (every row
    the evaluation executes already is one).
    """
    dp, drv = row_deltas(row)
    return deltas_to_target(pos_m, rot, dp, drv)


def deltas_to_target(
    pos_m: np.ndarray, rot: np.ndarray, delta_pos_m: np.ndarray, delta_rotvec_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``row_to_target`` for deltas already scaled by ``row_deltas`` (a caller that needs them too)."""
    return pos_m + delta_pos_m, rotvec_to_mat(delta_rotvec_rad) @ rot


# --- robot state and observation ----------------------------------------------------------------


@dataclass
class RobotState:
    """Everything the controller needs at one tick. Backends refresh the arrays in place."""

    q_rad: np.ndarray
    dq_rad_per_s: np.ndarray
    tcp_pos_base_m: np.ndarray  # (3,)
    tcp_rot_base: np.ndarray  # (3, 3) base_R_tcp
    jac_base: np.ndarray  # (6, n): [linear; angular] TCP Jacobian in the base frame
    mass_matrix: np.ndarray  # (n, n)
    coriolis_nm: np.ndarray  # (n,) c(q, dq) the controller must add
    gravity_nm: np.ndarray  # (n,) g(q) the controller must add (0 where the robot adds it)
    wrench_base_n: np.ndarray  # (6,) external force/torque on the end effector, base frame
    gripper_opening_m: float = 0.0
    time_s: float = 0.0

    @classmethod
    def zeros(cls, n_joints: int = 7) -> RobotState:
        """A state of ``n_joints`` joints at zero, identity orientation and unit mass matrix."""
        return cls(
            q_rad=np.zeros(n_joints),
            dq_rad_per_s=np.zeros(n_joints),
            tcp_pos_base_m=np.zeros(3),
            tcp_rot_base=np.eye(3),
            jac_base=np.zeros((6, n_joints)),
            mass_matrix=np.eye(n_joints),
            coriolis_nm=np.zeros(n_joints),
            gravity_nm=np.zeros(n_joints),
            wrench_base_n=np.zeros(6),
        )

    def tcp_velocity(self) -> np.ndarray:
        """[v; w] (6,) in the base frame."""
        return self.jac_base @ self.dq_rad_per_s


@dataclass
class Observation:
    """What a policy and a coach see at one env step.

    Images are upright RGB (row 0 is the top of the picture), HxWx3 uint8, keyed ``"wrist"`` and
    ``"overview"``, on every backend: the env makes them upright (LIBERO: robosuite renders upside
    down, ``envs/libero.py`` rotates by 180 degrees exactly as openpi's and OpenVLA-OFT's LIBERO
    examples do before sending, so these upright images are what those checkpoints were trained
    on). Policy adapters send them as they are; one rotates only for a model trained on rotated
    images.

    ``state`` is the proprioceptive vector the LIBERO/openpi convention uses: TCP position (3),
    TCP orientation as axis-angle (3), gripper finger positions (2). ``privileged`` carries
    simulator state for stand-in policies only; real policies must not read it.
    """

    step: int
    time_s: float
    instruction: str
    ee_pos_base_m: np.ndarray
    ee_rot_base: np.ndarray  # (3, 3) rotation matrix base_R_ee
    gripper_opening_m: float
    wrench_base_n: np.ndarray
    state: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    privileged: dict[str, Any] = field(default_factory=dict)
    joint_pos_rad: np.ndarray | None = None  # arm joint positions (RDT-style policies need them)

    @classmethod
    def from_robot_state(
        cls,
        s: RobotState,
        *,
        step: int,
        time_s: float,
        instruction: str,
        gripper_opening_m: float,
        state: np.ndarray,
        images: dict[str, np.ndarray],
        privileged: dict[str, Any],
    ) -> Observation:
        """An observation whose pose, wrench and joints are copies of ``s`` (backends reuse ``s``)."""
        return cls(
            step=step,
            time_s=time_s,
            instruction=instruction,
            ee_pos_base_m=s.tcp_pos_base_m.copy(),
            ee_rot_base=s.tcp_rot_base.copy(),
            gripper_opening_m=gripper_opening_m,
            wrench_base_n=s.wrench_base_n.copy(),
            state=state,
            images=images,
            privileged=privileged,
            joint_pos_rad=s.q_rad.copy(),
        )


# --- mode strings --------------------------------------------------------------------------------

# ProtocolConfig.violation_rate: the rate the 3-consecutive force rule samples at, env step or tick.
VIOLATION_RATES: tuple[str, ...] = ("env", "physics")
# AdaptorConfig.alpha_mode: alpha_force per axis or from the force norm (impedance.alpha_force).
ALPHA_MODES: tuple[str, ...] = ("axis", "norm")
# AdaptorConfig.orientation_damping (adaptor.py's docstring says what each means).
ORIENTATION_DAMPING_MODES: tuple[str, ...] = ("unit", "unit_capped", "lambda")
# How the orientation gains follow a task's reference mass (AdaptorConfig.rotation_scale):
# "inertia": K_o by I_o / I_ref, I_ref = orientation_ratio * m_ref, damped on I_o;
# "translation": by the translational axes' mass scale, unit-inertia damping (as first landed);
# "none": as without a reference mass (0.15 of the unscaled K, unit-inertia damping).
ROTATION_SCALE_MODES: tuple[str, ...] = ("inertia", "translation", "none")
# TaskSpec.motion_axis_role and the scenario library's primary_axis_role.
MOTION_AXIS_ROLES: tuple[str, ...] = ("free", "transmit")
# VLMCoachConfig.mode / CoachSpec.mode: the paper's two prompts or one combined prompt.
COACH_MODES: tuple[str, ...] = ("two_step", "combined")
# ApproachConfig.gate: where the approach limiter expects a touch (motion.py's docstring).
APPROACH_GATES: tuple[str, ...] = ("command", "proximity")


def check_choice(name: str, value: object, allowed: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``allowed``, else raise ValueError naming the allowed set."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")
    return value


# --- task ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImpedanceRange:
    """Translational stiffness range [N/m] a coach may choose from for one task.

    This is the task's context ("wiping a whiteboard: 300-700 N/m"), inside the hardware range that
    ``impedance.GainLimits`` enforces.
    """

    min_n_per_m: float
    max_n_per_m: float

    def __post_init__(self) -> None:
        if not (0 < self.min_n_per_m <= self.max_n_per_m):
            raise ValueError(f"invalid impedance range [{self.min_n_per_m}, {self.max_n_per_m}] N/m")

    def clip(self, stiffness_n_per_m: np.ndarray) -> np.ndarray:
        """``stiffness_n_per_m`` clipped into the range."""
        return np.clip(stiffness_n_per_m, self.min_n_per_m, self.max_n_per_m)

    def lerp(self, fraction: float) -> float:
        """The stiffness a fraction of the way from the range's minimum to its maximum."""
        return self.min_n_per_m + float(np.clip(fraction, 0.0, 1.0)) * (self.max_n_per_m - self.min_n_per_m)


@dataclass(frozen=True)
class TaskSpec:
    """What a task is: its id, instruction, time limit and the context a coach may use."""

    task_id: str
    instruction: str
    max_env_steps: int
    control_hz: float
    physics_hz: float
    impedance_range: ImpedanceRange
    benchmark: str = "mujoco"
    notes: str = ""
    # How the primary motion axis relates to the task force (MOTION_AXIS_ROLES): "free" (motion is
    # not resisted, e.g. wiping strokes: lower K along it) or "transmit" (the motion itself must
    # push, e.g. a heavy box: keep K along it high and let alpha_force bound the force).
    motion_axis_role: str = "free"
    # The adaptor's motion model (motion.py, impedance.bandwidth_scale): the stiffness of what
    # the arm touches, for the first-touch speed bound (ISO/TS 15066: F = v sqrt(k m)), measured per
    # backend from first-touch peaks (docs/RESULTS.md); and the effective mass the coach's N/m are
    # meant for (None: no scaling; LIBERO's armature-heavy Panda: scaled to OSC's bandwidth).
    contact_stiffness_n_per_m: float = 8.0e4  # MuJoCo, measured (scripts/first_touch.py R2)
    reference_mass_kg: float | None = None
    # The orientation damping ratio on the wrist's own inertia, where the gains follow it (with a
    # reference mass; None: the adaptor's 0.707). ManiSkill's light wrist: overdamped, so a turn
    # takes as long per env step as under its benchmark controller (docs/RESULTS.md).
    orientation_zeta: float | None = None
    # How the orientation gains follow the reference mass (ROTATION_SCALE_MODES): "inertia" for an
    # armature-heavy wrist (LIBERO); our MuJoCo arm's light wrist "none" (docs/RESULTS.md, issue
    # 10's sixth session: on the wrist's inertia R1's push bounced, 7-11 runs over 30 N per episode;
    # with the translational scale the drill's rotations saturated the wrist's torque).
    rotation_scale: str = "inertia"

    def __post_init__(self) -> None:
        check_choice("TaskSpec.motion_axis_role", self.motion_axis_role, MOTION_AXIS_ROLES)
        check_choice("TaskSpec.rotation_scale", self.rotation_scale, ROTATION_SCALE_MODES)

    @property
    def ticks_per_step(self) -> int:
        """Physics ticks per env step."""
        return round(self.physics_hz / self.control_hz)


# --- evaluation names ----------------------------------------------------------------------------


class Stage(enum.StrEnum):
    """The two stages of the protocol (evaluation/protocol.py)."""

    BASELINE = "baseline"  # the benchmark's own controller
    ADAPTOR = "adaptor"  # the adaptor's coached variable impedance


class Outcome(enum.StrEnum):
    """How an episode ended (evaluation/protocol.py; SPEC.md section 3 names the first four)."""

    SUCCESS = "success"
    FORCE_VIOLATION = "force_violation"
    TIMEOUT = "timeout"
    ERROR = "error"  # a policy, runtime or input failure; the reason is recorded
    TASK_FAILURE = "task_failure"  # the task's own failure rule, e.g. the box tipped


STAGES: tuple[str, ...] = tuple(s.value for s in Stage)
OUTCOMES: tuple[str, ...] = tuple(o.value for o in Outcome)
