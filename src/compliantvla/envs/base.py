"""The Env protocol every backend (own MuJoCo scenes, LIBERO, ManiSkill, the real Franka) implements.

An env offers two ways to advance time, one per evaluation stage:

- ``step_baseline(action)``: one env step with the benchmark's own controller (our MuJoCo scenes: a
  stiff fixed Cartesian impedance; LIBERO: OSC_POSE; ManiSkill: pd_ee_delta_pose). Returns the
  wrist wrench sampled at every physics tick of that step.
- the tick interface used by the adaptor: ``robot_state()`` (refreshed in place, no allocation),
  ``apply(torque_nm, gripper)`` and ``tick()`` (one physics step, e.g. 1 ms).

Frames: positions, rotations and wrenches are in the robot base frame. The wrench is the external
force [N] and torque [Nm] the environment applies on the end effector at the wrist flange,
gravity-compensated for the hand (free space reads ~0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from compliantvla.coach.base import ImpedanceRange
from compliantvla.controller import RobotState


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
    # How the primary motion axis relates to the task force: "free" (motion is not resisted, e.g.
    # wiping strokes: lower K along it) or "transmit" (the motion itself must push, e.g. a heavy
    # box: keep K along it high and let alpha_force bound the force).
    motion_axis_role: str = "free"
    # The adaptor's motion model (motion.py, impedance.bandwidth_scale): the stiffness of what
    # the arm touches, for the first-touch speed bound (ISO/TS 15066: F = v sqrt(k m)), measured per
    # backend from first-touch peaks (docs/RESULTS.md); and the effective mass the coach's N/m are
    # meant for (None: no scaling; LIBERO's armature-heavy Panda: scaled to OSC's bandwidth).
    contact_stiffness_n_per_m: float = 8.0e4  # MuJoCo, measured (scripts/first_touch.py R2)
    reference_mass_kg: float | None = None

    @property
    def ticks_per_step(self) -> int:
        return round(self.physics_hz / self.control_hz)


@dataclass
class Observation:
    """What a policy and a coach see at one env step.

    Images are upright RGB (row 0 is the top of the picture), HxWx3 uint8, keyed ``"wrist"`` and
    ``"overview"``; adapters for policies trained on flipped renders (LIBERO) flip them themselves.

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


@runtime_checkable
class Env(Protocol):
    task: TaskSpec

    def reset(self, seed: int) -> Observation: ...

    def observe(self, images: bool = False) -> Observation: ...

    def success(self) -> bool: ...

    def failure(self) -> str | None:
        """A task-specific failure that ends the episode (e.g. "box tipped"), else None."""
        ...

    def step_baseline(self, action: np.ndarray) -> np.ndarray:
        """One env step with the benchmark's own controller; returns (ticks, 6) wrist wrenches."""
        ...

    def robot_state(self) -> RobotState: ...

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None: ...

    def tick(self) -> None: ...

    def close(self) -> None: ...
