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

The data an env hands out (``TaskSpec``, ``Observation``, ``RobotState``) lives in ``formats.py``;
re-exported here for code that imported it from this module.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from compliantvla.formats import (  # noqa: F401  (re-exported)
    ImpedanceRange,
    Observation,
    RobotState,
    TaskSpec,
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
