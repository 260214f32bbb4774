"""Stand-in for T7 (LIBERO 10 #3): put the black bowl in the bottom drawer of the cabinet and close it.

The bottom drawer of ``white_cabinet_1`` (slide joint ``white_cabinet_1_bottom_level``, range
-0.16..0.01 m) starts open at about -0.146 (toward -y). LIBERO's goal is ``In`` the drawer's
region (which slides with it) and ``Close``: for ``WhiteCabinet`` that is qpos > 0, strictly, so
the push has to go to the stop (the front panel meets the cabinet's shelf at about +0.002).

1. Pick: top-down rim grasp of ``akita_black_bowl_1`` on its -x side, fingers along x. The hand
   must have finished turning before it descends (``hold_while_turning``): with the bowl close to the start
   pose the fingers were still 17 degrees off when they closed and the bowl slipped out. Holds use
   ``HOLD_TOL_M`` (see there; the first attempt's holds lasted one row).
2. Place: the open part of the drawer lies under the middle and top drawers' handle bars, which
   stand 3 cm proud of the cabinet's face; lowered at the region's centre, the bowl's rim caught on
   the top drawer's handle (50 N). So the bowl is lowered 8 mm clear of the handles until its rim
   is below the middle drawer's handle, then slid inward to the middle of the open part (8 mm off
   the drawer's front wall) and released 12 mm above the floor.
3. Close: a top-down hand cannot push it shut (its palm, 3-12 cm above the TCP, meets the middle
   drawer's handle and the cabinet's face; in the first attempt link 5 hit the cabinet's top and
   the drawer stopped at -0.045). A level hand facing +y puts link 6 on the wine rack and OSC drifts
   15 cm off its target (found by IK plus a collision check). Pitched 45 degrees down with the
   fingers horizontal (``pitched``) the pose is reachable, the hand ends 3 cm below the TCP (the
   table is 4.6 cm below the handle) and stays 2 cm clear of the middle drawer's handle at the
   end. The closed fingertips push the handle bar along +y to 8 mm past closed; the last 1.2 cm
   go at 1.5 mm per step: at 4 cm/s the stop read 129 N for one sample.

Measured clean (severity 0), seeds 0-9: 10/10 in both stages, median env-rate peak 9 N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    HOLD_TOL_M,
    OPEN,
    LiberoScriptedPolicy,
    drawer_open_axis,
    env_of,
    extent_along,
    hold_while_turning,
    pitched,
    rim_grasp_point,
    top_down,
)
from compliantvla.rotations import orientation_error

BOWL = "akita_black_bowl_1"
DRAWER_BODY = "white_cabinet_1_cabinet_bottom"
DRAWER_JOINT = "white_cabinet_1_bottom_level"
REGION_SITE = "white_cabinet_1_bottom_region"
HANDLE_GEOM = "white_cabinet_1_g40"  # the bottom drawer's handle bar
FRONT_WALL_GEOM = "white_cabinet_1_g35"  # the bottom drawer's front wall (inside the panel)
FLOOR_GEOM = "white_cabinet_1_g38"  # the bottom drawer's floor
UPPER_HANDLE_GEOM = "white_cabinet_1_g29"  # the middle drawer's handle bar, above the open drawer
CABINET_FRONT_GEOM = "white_cabinet_1_g22"  # the middle drawer's front panel (the cabinet's face)
TABLE_TOP_Z_M = -0.012
TIP_BEYOND_TCP_M = 0.009  # the closed fingertips reach this far past the TCP
ALIGN_FIRST = ("above", "turn")  # approach waypoints held until the hand has turned


@dataclass
class BowlInBottomDrawerClosePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T7"
    grip_below_rim_m: float = 0.012
    carry_z_m: float = 0.25
    rim_clearance_m: float = 0.008  # bowl rim to the upper drawers' handles / the front wall
    place_clearance_m: float = 0.012  # bowl bottom above the drawer's floor when released
    push_close_qpos_m: float = 0.008  # LIBERO's Close: qpos > 0 (joint limit 0.01)
    push_press_m: float = 0.006  # commanded beyond the closed position
    push_standoff_m: float = 0.05
    push_slow_m: float = 0.012  # the last part of the travel, pushed slowly
    push_pitch_rad: float = np.pi / 4  # approach 45 degrees down (level: link 6 hits the wine rack)
    align_tol_rad: float = 0.08  # hand turned to within this before descending
    push_roll_rad: float = -np.pi / 2  # fingers horizontal: the hand ends 3 cm below the TCP

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._pick: list[Waypoint] | None = None

    def _pick_place(self, env, u: np.ndarray) -> list[Waypoint]:
        """Rim grasp on the table, carried over the drawer, lowered in two steps, released."""
        z_up = np.array([0.0, 0.0, 1.0])
        inward = -u  # into the cabinet
        rim, centre = rim_grasp_point(env, BOWL, np.array([-1.0, 0.0, 0.0]))
        grasp = rim - self.grip_below_rim_m * z_up
        offset = grasp - centre  # TCP relative to the bowl's origin while held
        radius = float(np.linalg.norm(offset[:2])) + 0.002
        bottom_below_origin = float(centre[2] - TABLE_TOP_Z_M)
        height = float(rim[2] - TABLE_TOP_Z_M)
        region = env.site_pos_base(REGION_SITE)

        def face(geom: str, toward: np.ndarray) -> float:
            return float((env.geom_pos_base(geom) + extent_along(env, geom, toward) * toward) @ inward)

        s_wall = face(FRONT_WALL_GEOM, inward)  # the drawer front wall's inner face
        s_handle = face(UPPER_HANDLE_GEOM, u)  # the middle drawer's handle, its robot side
        s_front = face(CABINET_FRONT_GEOM, u)  # the cabinet's front face
        handle_bottom = float(env.geom_pos_base(UPPER_HANDLE_GEOM)[2]) - extent_along(
            env, UPPER_HANDLE_GEOM, z_up
        )
        floor = float(env.geom_pos_base(FLOOR_GEOM)[2]) + extent_along(env, FLOOR_GEOM, z_up)
        # (A) lowered clear of the upper handles until the rim is below them; (B) slid inward to the
        # middle of the drawer's open part and lowered to its floor
        s_a = s_handle - radius - self.rim_clearance_m
        s_b = 0.5 * (max(s_wall + radius + self.rim_clearance_m, s_a) + s_front - radius)
        lateral = region - (region @ inward) * inward
        bowl_a = lateral + s_a * inward
        bowl_b = lateral + s_b * inward
        bowl_a[2] = handle_bottom - height - 0.004 + bottom_below_origin
        bowl_b[2] = floor + self.place_clearance_m + bottom_below_origin
        a, b = bowl_a + offset, bowl_b + offset
        carry = np.array([a[0], a[1], self.carry_z_m])
        return [
            Waypoint(
                pos=grasp + 0.08 * z_up, step_m=0.012, tol_m=0.01, gripper=OPEN, name="above", max_steps=60
            ),
            Waypoint(pos=grasp, step_m=0.006, tol_m=0.004, gripper=OPEN, name="descend", max_steps=30),
            Waypoint(pos=grasp, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="settle", max_steps=5),
            Waypoint(pos=grasp, step_m=0.004, tol_m=HOLD_TOL_M, gripper=CLOSE, name="close", max_steps=10),
            Waypoint(
                pos=np.array([*grasp[:2], self.carry_z_m]),
                step_m=0.012,
                tol_m=0.015,
                gripper=CLOSE,
                name="lift",
                max_steps=40,
            ),
            Waypoint(pos=carry, step_m=0.014, tol_m=0.012, gripper=CLOSE, name="carry", max_steps=60),
            Waypoint(pos=a, step_m=0.01, tol_m=0.008, gripper=CLOSE, name="lower", max_steps=40),
            Waypoint(pos=b, step_m=0.006, tol_m=0.006, gripper=CLOSE, name="slide in", max_steps=30),
            Waypoint(pos=b, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="release", max_steps=8),
            Waypoint(
                pos=np.array([a[0], a[1], b[2] + 0.1]),
                step_m=0.012,
                tol_m=0.015,
                gripper=OPEN,
                name="retreat",
                max_steps=30,
            ),
        ]

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        u = drawer_open_axis(env, DRAWER_BODY)
        if self._pick is None:
            self._pick = self._pick_place(env, u)
        n_pick = len(self._pick)
        # fingers along x for the rim grasp (the bowl's -x side); pitched, fingers horizontal, to push
        if self.stage < n_pick - 1:
            self.home_rot = top_down(np.pi / 2)
        else:
            self.home_rot = pitched(-u, self.push_pitch_rad, self.push_roll_rad)
        turning = np.linalg.norm(orientation_error(self.home_rot, obs.ee_rot_base)) > self.align_tol_rad
        # the handle bar's robot-side face now, and where it is once closed (it slides along -u)
        handle = env.geom_pos_base(HANDLE_GEOM)
        face = handle + extent_along(env, HANDLE_GEOM, u) * u
        q = env.joint_qpos(DRAWER_JOINT)
        face_closed = face - (self.push_close_qpos_m - q) * u
        pre = face + self.push_standoff_m * u
        end = face_closed - (self.push_press_m - TIP_BEYOND_TCP_M) * u
        near = end + (self.push_press_m + self.push_slow_m) * u
        touch = face + (TIP_BEYOND_TCP_M - 0.003) * u  # fingertips 3 mm into the bar: contact at 8 mm/step
        return [
            *(hold_while_turning(wp, turning, ALIGN_FIRST) for wp in self._pick),
            hold_while_turning(
                Waypoint(
                    pos=pre + np.array([0.0, 0.0, 0.08]),
                    step_m=0.008,
                    tol_m=0.015,
                    gripper=CLOSE,
                    name="turn",
                    max_steps=60,
                ),
                turning,
                ALIGN_FIRST,
            ),
            Waypoint(pos=pre, step_m=0.008, tol_m=0.008, gripper=CLOSE, name="down", max_steps=30),
            Waypoint(pos=touch, step_m=0.008, tol_m=0.006, gripper=CLOSE, name="to handle", max_steps=20),
            Waypoint(pos=near, step_m=0.006, tol_m=0.006, gripper=CLOSE, name="push", max_steps=60),
            # slowly over the last centimetres: the front panel stops against the cabinet's shelf
            Waypoint(pos=end, step_m=0.0015, tol_m=0.002, gripper=CLOSE, name="push shut", max_steps=40),
            Waypoint(pos=end, step_m=0.004, tol_m=HOLD_TOL_M, gripper=CLOSE, name="hold", max_steps=40),
        ]
