"""Stand-in for T4 (LIBERO goal #0, open the middle drawer of the cabinet).

The handle bar is an unnamed collision geom (``wooden_cabinet_1_g29`` on body
``wooden_cabinet_1_cabinet_middle``), horizontal along the base x axis, on the drawer front that
faces +y. A top-down grasp collides with the cabinet top, so the gripper is pitched 90 degrees
(approach along -y, fingers closing vertically), goes in front of the bar, closes on it and pulls
along +y. The drawer joint ``wooden_cabinet_1_middle_level`` opens to negative qpos (LIBERO's
"open" is below -0.14 of the -0.16 limit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    LiberoScriptedPolicy,
    env_of,
    facing,
    pull_drawer_waypoints,
)

HANDLE_GEOM = "wooden_cabinet_1_g29"
PULL_AXIS = np.array([0.0, 1.0, 0.0])  # the drawer opens toward +y (base frame)


@dataclass
class OpenMiddleDrawerPolicy(LiberoScriptedPolicy):
    name: str = "scripted-T4"
    standoff_m: float = 0.08  # pre-grasp distance in front of the bar
    grasp_depth_m: float = 0.008  # TCP this far behind the bar's centre when closing
    pull_m: float = 0.19  # drawer travel asked for (the joint stops at 0.16)
    roll_rad: float = np.pi / 4  # diagonal fingers: the hand clears the plate lying in front

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._handle0: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        if self._handle0 is None:
            self._handle0 = env.geom_pos_base(HANDLE_GEOM).copy()
            self.home_rot = facing(-PULL_AXIS, self.roll_rad)
        return pull_drawer_waypoints(
            self._handle0, PULL_AXIS, self.pull_m, self.standoff_m, self.grasp_depth_m
        )
