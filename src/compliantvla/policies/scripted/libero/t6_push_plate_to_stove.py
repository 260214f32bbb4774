"""Stand-in for T6 (LIBERO goal #5): push the plate to the front of the stove.

The plate (11.5 g, rim boxes rising 1.6 cm) lies right in front of the cabinet, whose drawer
handles leave no room for the hand behind it, and the cream cheese box sits on the straight line
to the goal. So the closed fingers are lowered *inside* the plate, next to the rim on the side the
plate must move to, and drag it in two straight legs that keep it clear of the box: along +y to the
goal's y, then along -x to the goal (``main_table_stove_front_region``). The fingers hold just
above the plate's floor (pressing on it pins the plate; too high, they skip over the rim). The
hand is turned 90 degrees so its 20 cm width lies along x, away from the cabinet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import CLOSE, LiberoScriptedPolicy, env_of, top_down

PLATE = "plate_1_main"
GOAL_SITE = "main_table_stove_front_region"
PLATE_INNER_RADIUS_M = 0.045


@dataclass
class PushPlateToStovePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T6"
    finger_above_plate_m: float = 0.007  # TCP height over the plate body's origin
    inset_m: float = 0.015  # fingers this far inside the rim

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._leg2_y: float | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        self.home_rot = top_down(np.pi / 2)
        plate = env.body_pos_base(PLATE)
        goal = env.site_pos_base(GOAL_SITE)
        z = plate[2] + self.finger_above_plate_m
        reach = PLATE_INNER_RADIUS_M - self.inset_m
        up = np.array([0.0, 0.0, 0.1])
        # leg 1: fingers near the +y rim, drag +y until the plate centre is at the goal's y
        leg1_in = np.array([plate[0], plate[1] + reach, z])
        leg1_end = np.array([plate[0], goal[1] + reach, z])
        # leg 2: fingers near the -x rim, drag -x to the goal's x
        if self.stage <= 3 or self._leg2_y is None:
            self._leg2_y = float(plate[1])
        leg2_in = np.array([plate[0] - reach, self._leg2_y, z])
        leg2_end = np.array([goal[0] - reach, self._leg2_y, z])
        return [
            Waypoint(
                pos=leg1_in + up, step_m=0.014, tol_m=0.012, gripper=CLOSE, name="above 1", max_steps=60
            ),
            Waypoint(pos=leg1_in, step_m=0.01, tol_m=0.006, gripper=CLOSE, name="down 1", max_steps=25),
            Waypoint(pos=leg1_end, step_m=0.007, tol_m=0.012, gripper=CLOSE, name="drag +y", max_steps=80),
            Waypoint(pos=leg1_end + up, step_m=0.01, tol_m=0.015, gripper=CLOSE, name="lift", max_steps=20),
            Waypoint(
                pos=leg2_in + up, step_m=0.012, tol_m=0.012, gripper=CLOSE, name="above 2", max_steps=40
            ),
            Waypoint(pos=leg2_in, step_m=0.01, tol_m=0.006, gripper=CLOSE, name="down 2", max_steps=25),
            Waypoint(pos=leg2_end, step_m=0.007, tol_m=0.012, gripper=CLOSE, name="drag -x", max_steps=80),
        ]
