"""Stand-in for T7 (LIBERO 10 #3): put the black bowl in the bottom drawer of the cabinet and close it.

First attempt, not tuned (see the README's LIBERO section for what it scores). The bottom drawer
of ``white_cabinet_1`` starts open (toward -y). Top-down rim grasp of ``akita_black_bowl_1`` on
the table (the T3 grasp), lowered into the drawer's region (``white_cabinet_1_bottom_region``,
which slides with the drawer), released; then the closed fingers are lowered in front of the
drawer's handle bar (``white_cabinet_1_g40``) and push it shut along +y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    LiberoScriptedPolicy,
    drawer_open_axis,
    env_of,
    pick_place_waypoints,
    rim_grasp_point,
    top_down,
)

BOWL = "akita_black_bowl_1"
DRAWER_BODY = "white_cabinet_1_cabinet_bottom"
REGION_SITE = "white_cabinet_1_bottom_region"
HANDLE_GEOM = "white_cabinet_1_g40"


@dataclass
class BowlInBottomDrawerClosePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T7"
    grip_below_rim_m: float = 0.012
    carry_z_m: float = 0.25
    place_clearance_m: float = 0.02
    push_m: float = 0.17

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: np.ndarray | None = None
        self._place: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        # fingers along x: across the bowl's wall on its -x side and thin along the drawer's axis
        self.home_rot = top_down(np.pi / 2)
        if self._grasp is None:
            rim, centre = rim_grasp_point(env, BOWL, np.array([-1.0, 0.0, 0.0]))
            self._grasp = rim - np.array([0.0, 0.0, self.grip_below_rim_m])
            above_bottom = float(self._grasp[2] - (centre[2] - 0.012))
            offset = self._grasp[:2] - centre[:2]
            region = env.site_pos_base(REGION_SITE)
            # the exposed part of the open drawer: the region's centre shifted toward the opening
            u = drawer_open_axis(env, DRAWER_BODY)
            spot = region[:2] + 0.035 * u[:2]
            self._place = np.array([*(spot + offset), region[2] + above_bottom + self.place_clearance_m])
            handle = env.geom_pos_base(HANDLE_GEOM)
            self._push_start = handle + 0.04 * u + np.array([0.0, 0.0, 0.015])
            self._push_end = self._push_start - self.push_m * u
        up = np.array([0.0, 0.0, 0.12])
        return [
            *pick_place_waypoints(self._grasp, self._place, self.carry_z_m),
            Waypoint(
                pos=self._push_start + up,
                step_m=0.012,
                tol_m=0.012,
                gripper=CLOSE,
                name="above push",
                max_steps=50,
            ),
            Waypoint(
                pos=self._push_start, step_m=0.008, tol_m=0.008, gripper=CLOSE, name="down", max_steps=30
            ),
            Waypoint(
                pos=self._push_end, step_m=0.008, tol_m=0.01, gripper=CLOSE, name="push shut", max_steps=80
            ),
        ]
