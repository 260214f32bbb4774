"""Stand-in for T6 (LIBERO goal #5): push the plate to the front of the stove.

Success is LIBERO's ``On(plate_1, main_table_stove_front_region)``: the plate's origin inside the
region's 8 x 8 cm square (in front of the stove, at +y and -x of the plate's start) while the
plate touches the table.

The plate (11.5 g) is a 5.7 x 6.1 cm floor box 9 mm above the table and nine rim boxes sloping
30 degrees up and out, from r 4.1 cm at the table to r 7.3 cm and 1.9 cm high. Measured and
worked out (``plate_1_main``, mu 0.95 on the table):

- from inside, a finger meets the rim's inner slope, whose normal is mostly vertical: the push
  presses the plate onto the table (it stays, pinned) or lifts the finger over the rim (skips);
- from outside, the rim's outermost point is its top edge: a vertical finger face there pushes
  horizontally, and the plate slides before it tips (0.11 N to slide, 0.26 N to tip it over its
  far edge); a face tilted more than ~25 degrees presses the near edge down and tips it instead;
- the plate's -y edge is 2-5 cm in front of the bottom drawer's handle (y -0.145..-0.13,
  z 0.026-0.042) and 9 cm below the middle one's (z 0.095-0.112): the hand, turned so that its
  20 cm width lies along x (``top_down(pi/2)``: the other way, -pi/2, drives joint 7 into its
  limit) and pitched ``pitch_rad`` so that it leans toward +y, keeps its lower edge (3.7 cm above
  the TCP) between the two handles while the closed fingers reach down behind the plate; for the
  init states with the plate furthest back this leaves millimetres (single-step contact spikes
  with the handle, not 3 in a row);
- the cream cheese box (6 g) lies across every path to the goal, the bowl 1 cm beside the
  plate's -x edge: the cheese is pushed out of the way along -x first (toward the stove, where
  nothing is), with the closed fingers' -x face, their tips low (they ride over it otherwise);
- the fingers' flat +y face does not drag the plate sideways: the plate slides along it. So the
  face is turned (yaw) to point along the one straight push from the plate's start to the goal;
  the plate still drifts ~2 cm toward +x along the fingers, allowed for in ``aim_offset_m``;
- the in-chunk prediction moves on from a "down" waypoint as soon as it believes it is there,
  leaving the TCP ~1 cm high: downs are held (``HOLD_TOL_M``) until the TCP is at their height.

So: turn while travelling to the cheese's +x face, push the cheese to ``cheese_clear_x_m``, lift,
pass over the plate and go behind its edge low, lower, and push the plate, its top edge against
the fingers' +y face, straight to the goal, on until the plate itself is there (read at every
chunk). Rotation: ~95 degrees once (~55 env steps); episodes end at ~200-230 of the 300 steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    HOLD_TOL_M,
    UP,
    LiberoScriptedPolicy,
    env_of,
    top_down,
)
from compliantvla.rotations import orientation_error

PLATE = "plate_1_main"
CHEESE = "cream_cheese_1_main"
GOAL_SITE = "main_table_stove_front_region"
PLATE_RADIUS_M = 0.073  # the rim's top edge, where the fingers push
PLATE_ORIGIN_ABOVE_TABLE_M = 0.0025  # the plate's origin above the table top (body pos)
PUSH = 7  # index of the "push to goal" waypoint


def body_box_base(env, body: str) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi) around a body's collision box geoms, base frame [m]."""
    m, d = env.model, env.data
    b = m.body(body).id
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != b or not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        rot = env.world_R_base.T @ d.geom_xmat[g].reshape(3, 3)
        half = np.abs(rot) @ m.geom_size[g]
        c = env.world_R_base.T @ (d.geom_xpos[g] - env.world_p_base)
        lo, hi = np.minimum(lo, c - half), np.maximum(hi, c + half)
    return lo, hi


def leaning(yaw_rad: float, pitch_rad: float) -> np.ndarray:
    """``top_down(yaw_rad)`` pitched ``pitch_rad`` about the base x axis: the approach tilts toward
    -y, the hand leans toward +y (away from the cabinet)."""
    c, s = np.cos(pitch_rad), np.sin(pitch_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    return rx @ top_down(yaw_rad)


@dataclass
class PushPlateToStovePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T6"
    yaw_rad: float = np.pi / 2
    pitch_rad: float = np.deg2rad(15.0)
    finger_face_m: float = 0.026  # the closed fingers' faces along x, from the TCP
    # the fingers' +y face meets the plate's top edge this far ahead of the TCP (pitched hand)
    face_ahead_m: float = 0.0112
    # TCP above the table top (the fingertips reach 1.16 cm below it): pushing the plate, the
    # hand's lower edge stays above the drawer handle's top; the cheese (1.8 cm) needs them lower
    push_z_m: float = 0.02
    cheese_z_m: float = 0.013
    z_tol_m: float = 0.004
    transit_z_m: float = 0.02  # TCP above the pushing height on the way behind the plate
    cheese_gap_m: float = 0.012  # the fingers go down this far from the cheese's +x face
    plate_gap_m: float = 0.004  # ... and from the plate's edge (the handle is 2-5 cm behind)
    cheese_clear_x_m: float = 0.53  # the cheese is pushed until its +x face is here (base x)
    # the plate's target from the region's centre (8 x 8 cm): it drifts ~2 cm along the fingers
    # toward +x as it is pushed
    goal_offset_m: tuple[float, float] = (0.0, 0.015)
    # the push heads for the target shifted by this: a smaller turn of the fingers, whose
    # corner reaches toward the bottom handle the more they are turned
    aim_offset_m: tuple[float, float] = (0.025, 0.0)
    turned_tol_rad: float = 0.3
    align_tol_rad: float = 0.12
    via_tol_m: float = 0.02

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._plate0: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        plate = env.body_pos_base(PLATE)
        if self._plate0 is None:
            self._plate0 = plate.copy()
            lo, hi = body_box_base(env, CHEESE)
            self._cheese_y = 0.5 * (lo[1] + hi[1])
            self._cheese_from_x = float(hi[0])
            self._goal = env.site_pos_base(GOAL_SITE)[:2] + np.array(self.goal_offset_m)
            # one straight push, start to goal: the fingers' +y face turned to face along it
            # (the plate slides along the face rather than follow a sideways move)
            to_goal = self._goal + np.array(self.aim_offset_m) - self._plate0[:2]
            self._push_dir = to_goal / np.linalg.norm(to_goal)
            self._yaw_offset = float(np.arctan2(-self._push_dir[0], self._push_dir[1]))
        n = np.array([*self._push_dir, 0.0])
        self.home_rot = leaning(self.yaw_rad + self._yaw_offset, self.pitch_rad)
        rot_err = float(np.linalg.norm(orientation_error(self.home_rot, obs.ee_rot_base)))
        turned, aligned = rot_err < self.turned_tol_rad, rot_err < self.align_tol_rad
        tcp = obs.ee_pos_base_m
        table_z = float(plate[2] - PLATE_ORIGIN_ABOVE_TABLE_M)
        z_cheese, z_plate = table_z + self.cheese_z_m, table_z + self.push_z_m
        up = 0.06 * UP
        # cheese: the fingers' -x face against its +x face, pushed along -x
        ch_start = np.array(
            [self._cheese_from_x + self.finger_face_m + self.cheese_gap_m, self._cheese_y, z_cheese]
        )
        ch_end = np.array([self.cheese_clear_x_m + self.finger_face_m, self._cheese_y, z_cheese])
        # plate: the fingers' +y face against its -y edge; the TCP's path is the plate's, offset
        behind = -(PLATE_RADIUS_M + self.face_ahead_m) * n
        leg2 = np.array([*self._goal, z_plate]) + behind
        if self.stage == PUSH:
            # closed loop on the plate: on along the face's normal by what is left to go
            left = float(np.clip((self._goal - plate[:2]) @ self._push_dir, 0.0, 0.05))
            leg2 = np.array([*tcp[:2], z_plate]) + left * n
        if self.stage < PUSH - 1:  # behind the plate as it lies when the fingers go down
            self._start = np.array([*plate[:2], z_plate]) + behind - self.plate_gap_m * n
        start = self._start
        # a "down" is reached only at its height: the in-chunk prediction would move on at once
        # and leave the TCP a centimetre high (it rides over the cheese and the rim then)
        low = abs(float(tcp[2]) - z_cheese) < self.z_tol_m
        low_plate = abs(float(tcp[2]) - z_plate) < self.z_tol_m
        return [
            Waypoint(
                pos=ch_start + 0.08 * UP,
                step_m=0.016,
                tol_m=self.via_tol_m if turned else HOLD_TOL_M,
                gripper=CLOSE,
                name="above cheese",
                max_steps=80,
            ),
            Waypoint(
                pos=ch_start,
                step_m=0.01,
                tol_m=0.01 if aligned and low else HOLD_TOL_M,
                gripper=CLOSE,
                name="down cheese",
                max_steps=30,
            ),
            Waypoint(pos=ch_end, step_m=0.01, tol_m=0.01, gripper=CLOSE, name="push cheese", max_steps=30),
            Waypoint(
                pos=ch_end + up, step_m=0.012, tol_m=self.via_tol_m, gripper=CLOSE, name="up", max_steps=15
            ),
            # over the plate, then behind it low, over the rim's edge: the hand's lower edge (3.7 cm
            # above the TCP) passes between the bottom (z <= 0.042) and middle (z >= 0.095) drawer
            # handles, and the fingers go down clear of the bottom one's front
            Waypoint(
                pos=np.array([*plate[:2], z_plate]) + up,
                step_m=0.016,
                tol_m=self.via_tol_m,
                gripper=CLOSE,
                name="over plate",
                max_steps=30,
            ),
            Waypoint(
                pos=start + self.transit_z_m * UP + self.plate_gap_m * n,
                step_m=0.01,
                tol_m=0.01,
                gripper=CLOSE,
                name="behind plate",
                max_steps=30,
            ),
            Waypoint(
                pos=start,
                step_m=0.01,
                tol_m=0.01 if low_plate else HOLD_TOL_M,
                gripper=CLOSE,
                name="down plate",
                max_steps=30,
            ),
            Waypoint(pos=leg2, step_m=0.008, tol_m=0.01, gripper=CLOSE, name="push to goal", max_steps=60),
            Waypoint(
                pos=leg2 - 0.03 * n + up,
                step_m=0.01,
                tol_m=0.01,
                gripper=CLOSE,
                name="back off",
                max_steps=30,
            ),
        ]
