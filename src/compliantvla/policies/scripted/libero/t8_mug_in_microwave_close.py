"""Stand-in for T8 (LIBERO 10 #9): put the yellow and white mug in the microwave and close it.

INCOMPLETE first attempt: it grasps ``white_yellow_mug_1`` by the rim on the side away from its
handle, carries it at the height of the microwave's heating region and inserts it from the side
facing the robot (-x), releases and backs out. Closing the door (joint ``microwave_1_microjoint``,
open at about -1.58 rad) is not scripted yet, so this stand-in cannot succeed; it exists so that
the T8 rows of an evaluation run and measure the forces of the pick-and-insert part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    OPEN,
    TOP_DOWN,
    LiberoScriptedPolicy,
    env_of,
    rim_grasp_point,
)

MUG = "white_yellow_mug_1"
REGION_SITE = "microwave_1_heating_region"


@dataclass
class MugInMicrowavePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T8"
    grip_below_rim_m: float = 0.012
    insert_from_m: float = 0.18  # start of the horizontal insertion, in front of the region (-x)
    place_clearance_m: float = 0.02

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        self.home_rot = TOP_DOWN
        if self._grasp is None:
            rim, centre = rim_grasp_point(env, MUG, np.array([0.0, 1.0, 0.0]))
            self._grasp = rim - np.array([0.0, 0.0, self.grip_below_rim_m])
            above_bottom = float(self._grasp[2] - (centre[2] - 0.005))
            offset = self._grasp[:2] - centre[:2]
            region = env.site_pos_base(REGION_SITE)
            self._place = np.array(
                [*(region[:2] + offset), region[2] + above_bottom + self.place_clearance_m]
            )
        g, place = self._grasp, self._place
        front = place - np.array([self.insert_from_m, 0.0, 0.0])
        up = np.array([0.0, 0.0, 0.08])
        return [
            Waypoint(pos=g + up, step_m=0.012, tol_m=0.01, gripper=OPEN, name="above", max_steps=60),
            Waypoint(pos=g, step_m=0.006, tol_m=0.005, gripper=OPEN, name="descend", max_steps=25),
            Waypoint(pos=g, step_m=0.004, tol_m=0.0, gripper=CLOSE, name="close", max_steps=10),
            Waypoint(
                pos=np.array([*g[:2], front[2]]),
                step_m=0.01,
                tol_m=0.015,
                gripper=CLOSE,
                name="lift",
                max_steps=40,
            ),
            Waypoint(pos=front, step_m=0.012, tol_m=0.012, gripper=CLOSE, name="to front", max_steps=60),
            Waypoint(pos=place, step_m=0.008, tol_m=0.01, gripper=CLOSE, name="insert", max_steps=60),
            Waypoint(pos=place, step_m=0.004, tol_m=0.0, gripper=OPEN, name="release", max_steps=10),
            Waypoint(pos=front, step_m=0.01, tol_m=0.015, gripper=OPEN, name="back out", max_steps=40),
        ]
