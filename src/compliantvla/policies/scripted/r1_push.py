"""Stand-in for R1 (push the heavy box): go behind the box, lower the open fingers to the table,
push along the box-to-target line with both fingers on the face (two contacts 8 cm apart keep
the box from spinning, as a point contact would; the fork square to that face), back off.
Closed-loop on the box pose at every chunk: the push steers the box back onto its line."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import ScriptedPolicy, Waypoint

FINGERTIP_BELOW_TCP_M = 0.009  # finger pads reach this far past the TCP
FINGER_RADIUS_M = 0.012  # finger pad thickness along the push


@dataclass
class PushBoxPolicy(ScriptedPolicy):
    name: str = "scripted-R1"
    push_step_m: float = 0.01  # 20 cm/s
    clearance_m: float = 0.003
    steer_gain: float = 3.0  # the fork's sideways offset [m] per metre of the box's lateral error

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._u2: np.ndarray | None = None
        self._finished = False

    def plan(self, obs) -> list[Waypoint]:
        pv = obs.privileged
        box = pv["box_pos"]
        target = pv["target_xy"]
        half = float(pv["box_half"][0])
        to_target = target - box[:2]
        dist = float(np.linalg.norm(to_target))
        if self._u2 is None:
            # Push direction fixed once, from the first view; the fork of open fingers is turned
            # across it (yaw about the base z axis) so both fingers meet the face.
            self._u2 = to_target / max(dist, 1e-6)
            # square to the face the push meets (its normal within 45 degrees of the line), so both
            # fingers touch it together and the box turns with the fork instead of about one finger
            line_yaw = float(np.arctan2(self._u2[1], self._u2[0]))
            box_yaw = float(np.arctan2(pv["box_rot"][1, 0], pv["box_rot"][0, 0]))
            yaw = line_yaw + ((box_yaw - line_yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)
            c, s_ = np.cos(yaw), np.sin(yaw)
            self.home_rot = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ obs.ee_rot_base
        u2 = self._u2
        along = float(to_target @ u2)
        u = np.array([u2[0], u2[1], 0.0])
        z_push = pv["table_z"] + FINGERTIP_BELOW_TCP_M + self.clearance_m
        behind = np.array([*(box[:2] - u2 * (half + FINGER_RADIUS_M + 0.05)), z_push])
        done = along <= 0.008 or dist <= 0.01
        # Steered, as a pusher must be: a box pushed on its face along a fixed line slips and turns
        # (3-5 cm sideways on a 15 cm push), and the pads' friction drags it along with the fork's
        # sideways motion: so the fork leans to the other side of the line than the box went.
        n2 = np.array([-u2[1], u2[0]])
        lat = float((box[:2] - target) @ n2)
        offset = float(np.clip(-self.steer_gain * lat, -0.03, 0.03))
        push_goal = np.array([*(target - u2 * (half + FINGER_RADIUS_M) + n2 * offset), z_push])
        if done:
            self._finished = True
        down = np.array([0.0, 0.0, -1.0])
        open_ = -1.0
        plan = [
            Waypoint(
                pos=behind + np.array([0.0, 0.0, 0.13]), step_m=0.02, tol_m=0.01, gripper=open_, name="above"
            ),
            Waypoint(
                pos=behind,
                step_m=0.008,
                tol_m=0.01,
                gripper=open_,
                surface_normal=down,
                name="descend",
                max_steps=100,
            ),
            Waypoint(
                pos=push_goal,
                step_m=self.push_step_m,
                tol_m=0.004,
                gripper=open_,
                surface_normal=u,
                name="push",
                max_steps=300,
            ),
            Waypoint(
                pos=push_goal - 0.08 * u + [0, 0, 0.1], step_m=0.01, tol_m=0.01, gripper=open_, name="retreat"
            ),
        ]
        if self._finished and self.stage == 2:
            self.stage = 3  # the box is there: stop pushing, back off
        return plan
