"""Stand-in for T8 (LIBERO 10 #9): put the yellow and white mug in the microwave and close it.

LIBERO's goal: the mug's origin ``In`` ``microwave_1_heating_region`` and ``Close`` (for
``Microwave``: door joint ``microwave_1_microjoint`` > -0.005 rad; it opens to negative angles and
starts between -1.41 and -2.06 rad across the init states). The microwave's opening faces -y, not
the robot: the door is hinged about z at the opening's -x edge and, open, lies along -y in front
of the robot (the first attempt inserted the mug from -x, into the side wall).

1. Grasp: the mug is 10.3 cm tall and the opening 14 cm (floor 3.2 cm, ceiling 17.5 cm above the
   table), so a top-down rim grasp cannot go in: the palm sits 3-12 cm above the TCP. The mug's
   handle points -y (out of the opening) in every init state; the hand takes its vertical bar from
   behind, approaching +y pitched 45 degrees down with the fingers horizontal (``pitched``, as in
   T7, where a level hand put link 6 on the wine rack), and the 31 g mug hangs from it. The hand
   must have finished its 1.7 rad turn before it moves onto the handle.
2. Insert: carried 1.5 cm above the microwave's floor, centred in the opening (the 20.4 cm hand
   has 2 mm per side in the 20.8 cm opening: its palm reaches the front plane at full depth),
   pushed in along +y until the handle's outer face is at the closed door's inner face (origin
   6.6 cm behind the front; the cup's far side then 2 cm from the back wall), set down, released,
   backed out.
3. Close: lifted to 26 cm, above the door and the microwave, while turning back top-down; the
   closed fingers come down 2 cm off the door's outer face, 17 cm from the hinge, and push it
   along the arc around the hinge (read live from the door panel's pose and the joint anchor),
   the target leading the door by 0.3 rad; the last 0.2 rad slowly (door and hand hitting the
   frame together read ~50 N). The TCP is 17.6 cm up so that the palm (from 3.1 cm above the TCP)
   passes over the door's top (19.6 cm) and the microwave's (19.5 cm) while the fingers hold the
   door's top 3 cm: at 16 cm the palm rode on the door's top edge (38 N down) and stalled it.

Tolerances of the free-space waypoints are loose (2-4 cm): the adaptor stage settles 1-3 cm off
OSC-sized targets, and with tight ones every waypoint ran to its step budget and the episode to
the time limit (3/10 timeouts, the rest succeeding after 470-517 of 520 steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    HOLD_TOL_M,
    OPEN,
    TOP_DOWN,
    LiberoScriptedPolicy,
    env_of,
    extent_along,
    hold_while_turning,
    pitched,
)
from compliantvla.rotations import orientation_error

MUG = "white_yellow_mug_1_main"
MUG_HANDLE_GEOM = "white_yellow_mug_1_g1"  # the handle's vertical bar
DOOR_JOINT = "microwave_1_microjoint"
DOOR_GEOM = "microwave_1_g17"  # the door panel
DOOR_HANDLE_GEOM = "microwave_1_g14"  # the door's handle bar, on its outer face
FLOOR_GEOM = "microwave_1_g7"
OPENING_SIDE_GEOM = "microwave_1_g3"  # the wall left of the opening (-x)
PANEL_GEOM = "microwave_1_g4"  # the control panel's wall, right of the opening (+x)
ALIGN_FIRST = ("above", "up")


@dataclass
class MugInMicrowavePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T8"
    grasp_pitch_rad: float = np.pi / 4  # approach +y, 45 degrees down
    grasp_roll_rad: float = -np.pi / 2  # fingers horizontal: they pinch the handle's bar across x
    grasp_standoff_m: float = 0.06  # along the approach, before moving onto the handle
    lift_clearance_m: float = 0.015  # mug bottom above the microwave's floor while carried
    insert_depth_m: float = 0.066  # mug origin this far behind the microwave's front
    insert_from_m: float = 0.17  # the straight insertion along +y starts this far out
    door_push_radius_m: float = 0.17  # along the door from the hinge
    door_push_z_m: float = 0.176  # TCP height: fingers on the door's top 3 cm, the palm above it
    door_clear_m: float = 0.02  # fingers this far off the door's outer face on the way down
    door_lead_rad: float = 0.3  # the pushing target leads the door by this angle
    door_slow_rad: float = 0.2  # the last part of the swing, pushed slowly
    door_end_rad: float = 0.05  # pushed this far past closed (the joint stops at 0)
    align_tol_rad: float = 0.08  # hand turned to within this before "above" / "up" count as reached
    clear_z_m: float = 0.26  # above the door and the microwave, where the hand turns top-down

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._pick: list[Waypoint] | None = None

    def _mug_waypoints(self, env) -> list[Waypoint]:
        approach = pitched(np.array([0.0, 1.0, 0.0]), self.grasp_pitch_rad, self.grasp_roll_rad)[:, 2]
        handle = env.geom_pos_base(MUG_HANDLE_GEOM)
        mug = env.body_pos_base(MUG)
        offset = handle - mug  # TCP relative to the mug's origin while held
        x_axis = np.array([1.0, 0.0, 0.0])
        floor = float(env.geom_pos_base(FLOOR_GEOM)[2]) + extent_along(
            env, FLOOR_GEOM, np.array([0.0, 0.0, 1.0])
        )
        front = float(env.geom_pos_base(FLOOR_GEOM)[1]) - extent_along(
            env, FLOOR_GEOM, np.array([0.0, 1.0, 0.0])
        )
        carry_z = floor + self.lift_clearance_m + offset[2]
        left = float(env.geom_pos_base(OPENING_SIDE_GEOM)[0]) + extent_along(env, OPENING_SIDE_GEOM, x_axis)
        right = float(env.geom_pos_base(PANEL_GEOM)[0]) - extent_along(env, PANEL_GEOM, x_axis)
        inside = np.array([0.5 * (left + right), front + self.insert_depth_m, 0.0]) + offset
        inside[2] = carry_z
        outside = inside - np.array([0.0, self.insert_from_m, 0.0])
        pre = handle - self.grasp_standoff_m * approach
        placed = inside - np.array([0.0, 0.0, self.lift_clearance_m - 0.004])
        return [
            Waypoint(
                pos=pre + np.array([0.0, 0.0, 0.04]),
                step_m=0.012,
                tol_m=0.02,
                gripper=OPEN,
                name="above",
                max_steps=70,
            ),
            Waypoint(pos=pre, step_m=0.008, tol_m=0.01, gripper=OPEN, name="pre", max_steps=20),
            Waypoint(pos=handle, step_m=0.005, tol_m=0.004, gripper=OPEN, name="in", max_steps=25),
            Waypoint(pos=handle, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="settle", max_steps=5),
            Waypoint(pos=handle, step_m=0.004, tol_m=HOLD_TOL_M, gripper=CLOSE, name="close", max_steps=10),
            Waypoint(
                pos=np.array([*handle[:2], carry_z]),
                step_m=0.008,
                tol_m=0.02,
                gripper=CLOSE,
                name="lift",
                max_steps=25,
            ),
            Waypoint(pos=outside, step_m=0.012, tol_m=0.03, gripper=CLOSE, name="to front", max_steps=40),
            Waypoint(pos=inside, step_m=0.008, tol_m=0.01, gripper=CLOSE, name="insert", max_steps=45),
            Waypoint(pos=placed, step_m=0.004, tol_m=0.005, gripper=CLOSE, name="set down", max_steps=10),
            Waypoint(pos=placed, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="release", max_steps=8),
            Waypoint(
                pos=placed - np.array([0.0, 0.15, 0.0]),
                step_m=0.01,
                tol_m=0.03,
                gripper=OPEN,
                name="back out",
                max_steps=30,
            ),
        ]

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        if self._pick is None:
            self._pick = self._mug_waypoints(env)
        n_pick = len(self._pick)
        if self.stage < n_pick:
            self.home_rot = pitched(np.array([0.0, 1.0, 0.0]), self.grasp_pitch_rad, self.grasp_roll_rad)
        else:
            self.home_rot = TOP_DOWN
        turning = np.linalg.norm(orientation_error(self.home_rot, obs.ee_rot_base)) > self.align_tol_rad
        # the door: hinge, angle (0 closed, negative open) and the arc the pushing fingers follow
        m, d = env.model, env.data
        jid = m.joint(DOOR_JOINT).id
        hinge = env.world_R_base.T @ (d.xanchor[jid] - env.world_p_base)
        q = env.joint_qpos(DOOR_JOINT)
        door = env.geom_pos_base(DOOR_GEOM)
        rot = env.world_R_base.T @ d.geom_xmat[m.geom(DOOR_GEOM).id].reshape(3, 3)
        along = np.array([rot[0, 0], rot[1, 0], 0.0])  # the panel's long axis, hinge -> free edge
        along /= np.linalg.norm(along)
        if (door - hinge) @ along < 0:
            along = -along
        out = np.array([along[1], -along[0], 0.0])  # the outer face's normal: the handle's side
        if (env.geom_pos_base(DOOR_HANDLE_GEOM) - hinge) @ out < 0:
            out = -out
        side = 1.0 if out @ np.array([along[1], -along[0], 0.0]) > 0 else -1.0
        outer = float(out @ (door - hinge)) + extent_along(env, DOOR_GEOM, out)
        finger = 0.012  # half thickness of the closed fingers

        def arc(angle: float, clear: float) -> np.ndarray:
            c, s = np.cos(angle - q), np.sin(angle - q)
            a = np.array([c * along[0] - s * along[1], s * along[0] + c * along[1], 0.0])
            o = side * np.array([a[1], -a[0], 0.0])
            p = hinge + self.door_push_radius_m * a + (outer + finger + clear) * o
            p[2] = self.door_push_z_m
            return p

        start = arc(q, self.door_clear_m)
        target = arc(min(q + self.door_lead_rad, -self.door_slow_rad), -0.004)
        shut = arc(min(q + 0.4 * self.door_lead_rad, self.door_end_rad), -0.004)
        end = arc(self.door_end_rad, -0.004)
        back = self._pick[-1].pos
        wps = [
            *self._pick,
            Waypoint(
                pos=np.array([back[0], back[1], self.clear_z_m]),
                step_m=0.012,
                tol_m=0.04,
                gripper=CLOSE,
                name="clear",
                max_steps=30,
            ),
            Waypoint(
                pos=start + np.array([0.0, 0.0, 0.1]),
                step_m=0.012,
                tol_m=0.04,
                gripper=CLOSE,
                name="up",
                max_steps=60,
            ),
            Waypoint(pos=start, step_m=0.01, tol_m=0.015, gripper=CLOSE, name="down", max_steps=30),
            Waypoint(pos=target, step_m=0.008, tol_m=0.01, gripper=CLOSE, name="swing", max_steps=100),
            # the last part slowly: the door and the hand stop against the frame together
            Waypoint(pos=shut, step_m=0.003, tol_m=0.004, gripper=CLOSE, name="shut", max_steps=40),
            Waypoint(pos=end, step_m=0.004, tol_m=HOLD_TOL_M, gripper=CLOSE, name="hold", max_steps=30),
        ]
        return [hold_while_turning(w, turning, ALIGN_FIRST) for w in wps]
