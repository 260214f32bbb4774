"""Stand-in for T3 (LIBERO spatial #4): pick up the black bowl in the top drawer of the wooden
cabinet and place it on the plate.

The top drawer starts open with ``akita_black_bowl_1`` inside; its walls rise ~6 cm around the
bowl, 2 cm from the rim at the front panel. Top-down grasp of the rim on the side facing the
drawer's side wall nearest the robot (5 cm of room), the hand turned so the fingers close across
the bowl's wall there; lift clear of the drawer, carry above the plate, lower until the bowl's
bottom is just above the plate, open, back off upward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    LiberoScriptedPolicy,
    drawer_side_axis,
    env_of,
    pick_place_waypoints,
    rim_grasp_point,
    top_down,
    yaw_to_fingers,
)

BOWL = "akita_black_bowl_1"
PLATE = "plate_1_main"
DRAWER_BODY = "wooden_cabinet_1_cabinet_top"


@dataclass
class BowlDrawerToPlatePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T3"
    grip_below_rim_m: float = 0.012  # TCP this far below the rim's top edge when closing
    carry_z_m: float = 0.30  # carry height (base frame) clear of the cabinet
    place_clearance_m: float = 0.015  # bowl bottom this far above the plate's centre when released

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        if self._grasp is None:
            # grasp side: toward the drawer's side wall nearest the robot (5 cm of room there; the
            # front panel leaves 2 cm), fingers turned to close across the wall there
            side = drawer_side_axis(env, DRAWER_BODY)
            rim, centre = rim_grasp_point(env, BOWL, side)
            self.home_rot = top_down(yaw_to_fingers(side))
            self._grasp = rim - np.array([0.0, 0.0, self.grip_below_rim_m])
            self._grasp_below_bottom_m = float(self._grasp[2] - (centre[2] - 0.012))
            self._offset = self._grasp[:2] - centre[:2]
        g = self._grasp
        plate = env.body_pos_base(PLATE)
        place = np.array(
            [*(plate[:2] + self._offset), plate[2] + self._grasp_below_bottom_m + self.place_clearance_m]
        )
        return pick_place_waypoints(g, place, self.carry_z_m)
