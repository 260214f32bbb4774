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

from typing import Any, Protocol, runtime_checkable

import numpy as np

from compliantvla.formats import (  # noqa: F401  (re-exported)
    ImpedanceRange,
    Observation,
    RobotState,
    TaskSpec,
)


class FixedGains(Protocol):
    """The fixed Cartesian gains of a baseline controller that has them in N/m (our MuJoCo scenes)."""

    stiffness_n_per_m: float
    damping_ns_per_m: float


@runtime_checkable
class Env(Protocol):
    """Everything the evaluation loop (``evaluation/protocol.py``, ``evaluation/drill.py``,
    ``evaluation/runner.py``) reads from or calls on an env; every backend implements all of it.

    Per episode: ``reset``, then per env step either ``step_baseline`` (stage baseline) or
    ``ticks_per_step`` x (``robot_state``, ``apply``, ``tick``) followed by ``end_step`` (stage
    adaptor); after each env step ``robot_state``, ``success``, ``failure``; at the end
    ``task_metrics``; ``close`` when the env is no longer needed.
    """

    task: TaskSpec
    # The baseline controller's N/m gains, traced in the baseline stage; None where the benchmark's
    # controller has none (LIBERO's Lambda-scaled OSC, ManiSkill's joint PD behind pd_ee_delta_pose).
    baseline_gains: FixedGains | None

    def reset(self, seed: int) -> Observation:
        """Start the episode ``seed`` (the same seed gives the same initial state); returns its first
        observation (without images)."""
        ...

    def observe(self, images: bool = False) -> Observation:
        """The observation now; camera images (upright, ``formats.Observation``) only with
        ``images=True`` and an env built to render, else ``images`` is empty."""
        ...

    def render(self) -> dict[str, np.ndarray]:
        """``"wrist"`` and ``"overview"`` RGB images of the current state (HxWx3 uint8, upright), for
        the coach and episode recordings; {} for an env built without rendering."""
        ...

    def success(self) -> bool:
        """Whether the task is accomplished now (ends the episode as ``success``)."""
        ...

    def failure(self) -> str | None:
        """A task-specific failure that ends the episode (e.g. "box tipped"), else None."""
        ...

    def task_metrics(self) -> dict[str, Any]:
        """Per-episode extras for the results (plain JSON values; {} when the task has none)."""
        ...

    def step_baseline(self, action: np.ndarray) -> np.ndarray:
        """One env step with the benchmark's own controller; returns (ticks, 6) wrist wrenches."""
        ...

    def robot_state(self) -> RobotState:
        """The state at this physics tick, refreshed in place (the same object every call)."""
        ...

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None:
        """Command joint torques [Nm] (7,) and the gripper (-1 open .. +1 closed) for the next tick."""
        ...

    def tick(self) -> None:
        """Advance the physics by one tick (``1 / task.physics_hz`` s)."""
        ...

    def end_step(self) -> None:
        """Bookkeeping after an env step driven through the tick interface (step count, the
        benchmark's per-step state updates)."""
        ...

    def proximity_m(self, direction_base: np.ndarray) -> float | np.ndarray:
        """The wrist proximity sensor: the gap [m] from the hand to the next surface along
        ``direction_base`` (3,) (base frame; a (k, 3) batch gives (k,) gaps from one sensor
        read), ``inf`` beyond its range or where the backend has none
        (MuJoCo scenes and LIBERO: ``envs/proximity.py``; ManiSkill and a real arm without a
        wrist depth sensor: always ``inf``). Read by the approach limiter's proximity gate."""
        ...

    def close(self) -> None:
        """Release the simulator (renderers, processes); the env is not used afterwards."""
        ...
