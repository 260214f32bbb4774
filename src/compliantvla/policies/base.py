"""The Policy protocol and the action format every policy speaks.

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
robosuite's OSC), so a compliant controller that lags does not accumulate target error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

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


@runtime_checkable
class Policy(Protocol):
    """Anything that maps an observation to an action chunk.

    ``obs`` is an :class:`compliantvla.envs.base.Observation`. Implementations: stand-in scripted
    policies (``policies.scripted``), websocket clients for openpi servers, replayers.
    """

    name: str

    def reset(self, seed: int) -> None: ...

    def infer(self, obs: Any) -> ActionChunk: ...
