"""Stand-in for T5 (LIBERO goal #3): open the top drawer and put the bowl inside.

Two phases on the T4 scene: (1) the T4 drawer pull on the top drawer's handle bar
(``wooden_cabinet_1_g18``) with the pitched, diagonal hand, then let go and back off; (2) a top-down
rim grasp of ``akita_black_bowl_1`` on the table (the T3 grasp), carried above the cabinet and
lowered into the drawer's region (``wooden_cabinet_1_top_region``, which slides with the drawer).
The hand's orientation target switches with the phase.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    LiberoScriptedPolicy,
    drawer_open_axis,
    env_of,
    facing,
    pick_place_waypoints,
    pull_drawer_waypoints,
    rim_grasp_point,
    top_down,
)

HANDLE_GEOM = "wooden_cabinet_1_g18"
DRAWER_BODY = "wooden_cabinet_1_cabinet_top"
REGION_SITE = "wooden_cabinet_1_top_region"
BOWL = "akita_black_bowl_1"


@dataclass
class OpenTopDrawerPutBowlPolicy(LiberoScriptedPolicy):
    name: str = "scripted-T5"
    pull_m: float = 0.15  # short of the 0.16 m stop: pulling into it reads > 30 N
    grip_below_rim_m: float = 0.012
    carry_z_m: float = 0.33  # above the cabinet (top at ~0.23 m) with the bowl hanging below
    place_clearance_m: float = 0.02

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._pull: list[Waypoint] | None = None
        self._grasp: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        if self._pull is None:
            axis = drawer_open_axis(env, DRAWER_BODY)
            self._axis = axis
            self._pull = pull_drawer_waypoints(
                env.geom_pos_base(HANDLE_GEOM), axis, self.pull_m, release=True
            )
        n_pull = len(self._pull)
        if self.stage < n_pull:
            self.home_rot = facing(-self._axis, np.pi / 4)
        else:
            self.home_rot = top_down(0.0)
        if self._grasp is None or self.stage < n_pull:
            # the bowl's rim on its +y side: TOP_DOWN's fingers open along y and close across it
            rim, centre = rim_grasp_point(env, BOWL, np.array([0.0, 1.0, 0.0]))
            self._grasp = rim - np.array([0.0, 0.0, self.grip_below_rim_m])
            self._grasp_above_bottom_m = float(self._grasp[2] - (centre[2] - 0.012))
            self._offset = self._grasp[:2] - centre[:2]
        region = env.site_pos_base(REGION_SITE)
        place = np.array(
            [*(region[:2] + self._offset), region[2] + self._grasp_above_bottom_m + self.place_clearance_m]
        )
        return self._pull + pick_place_waypoints(
            self._grasp, place, self.carry_z_m, free_step_m=0.016, descend_step_m=0.008
        )
