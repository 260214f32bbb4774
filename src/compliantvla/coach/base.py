"""The Coach protocol: what a coach sees and what it advises.

A coach runs at ~1-2 Hz, off the safety path. It names the contact phase and proposes an anisotropic
translational stiffness K = diag(kx, ky, kz) [N/m] and damping D [N s/m] for the variable impedance
controller. The controller never waits for it (see ``coach.runner``).

``ImpedanceRange`` lives in ``formats.py`` (re-exported here).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from compliantvla.formats import ImpedanceRange


class Phase(enum.StrEnum):
    """Contact phases, in the paper's names."""

    FREE_MOTION = "Free_motion"
    APPROACHING = "Approaching"
    CONTACT = "Contact"
    RETREAT = "Retreat"


PHASES: tuple[Phase, ...] = tuple(Phase)


@dataclass
class CoachInput:
    """One snapshot the coach reasons about. Frames: everything in the robot base frame."""

    time_s: float
    instruction: str
    wrench_base_n: np.ndarray  # (6,) external force [N] and torque [Nm] on the end effector
    ee_velocity_m_per_s: np.ndarray  # (3,) TCP linear velocity
    gripper_closed: bool
    commanded_motion_m: np.ndarray  # (3,) translation the policy asked for over the last env step
    impedance_range: ImpedanceRange
    images: dict[str, np.ndarray] = field(default_factory=dict)  # "wrist", "overview": HxWx3 uint8
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Advice:
    """A coach's answer. ``stiffness_n_per_m`` and ``damping_ns_per_m`` are per axis x, y, z."""

    phase: Phase
    stiffness_n_per_m: np.ndarray
    damping_ns_per_m: np.ndarray
    reason: str = ""
    source: str = ""
    latency_s: float = 0.0
    time_s: float = 0.0  # sim time of the CoachInput it answers

    def __post_init__(self) -> None:
        self.phase = Phase(self.phase)
        self.stiffness_n_per_m = np.asarray(self.stiffness_n_per_m, dtype=np.float64).reshape(3)
        self.damping_ns_per_m = np.asarray(self.damping_ns_per_m, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(self.stiffness_n_per_m)) and np.all(np.isfinite(self.damping_ns_per_m))):
            raise ValueError("advice contains non-finite gains")
        if np.any(self.stiffness_n_per_m <= 0) or np.any(self.damping_ns_per_m < 0):
            raise ValueError("advice gains must be positive")


@runtime_checkable
class Coach(Protocol):
    """Anything that turns a CoachInput into Advice. May be slow; may raise."""

    name: str
    needs_images: bool

    def advise(self, inp: CoachInput) -> Advice: ...
