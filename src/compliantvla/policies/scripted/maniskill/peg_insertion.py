"""Stand-in for T1 (ManiSkill PegInsertionSide-v1): grasp the peg's tail half from above, lift,
carry it onto the hole's axis head first, servo the peg onto the axis there, push it in.

Privileged state (base frame, from ``ManiSkillEnv.privileged``): ``peg_pos/rot`` (peg centre; its
x axis runs tail -> orange head), ``goal_pos/rot`` (the peg pose with its head at the hole centre;
x = the insertion direction), ``hole_pos/rot`` (the hole centre; x = the insertion direction),
``peg_half_size_m`` (half length, radius, radius), ``hole_radius_m``.

Geometry: the box is as deep as the peg's half length (its faces at hole-frame x = -/+ half
length), the hole is 3 mm wider than the peg per side, and success needs the head within 1.5 cm of
the hole centre (so 7-11 cm of the peg inside the box), within 100 env steps (5 s).

Measured pitfalls (seeds 0-9, clean) and what the strategy does about them:

- Sag: under ``pd_ee_delta_pose`` (joint PD, stiffness 1000) the TCP settles 3-7 mm below its
  target while it holds the peg (the peg's weight against a re-based delta controller), 2-3 mm
  off sideways, and a long peg pitches ~1.5 deg head-down; the head then met the box face under
  the hole and the push stalled at ~13 N. The align and insert targets therefore carry an
  integral trim (position and rotation), updated at every chunk from the TCP's error across the
  axis and its orientation error, inside ``trim_window_m`` / ``trim_window_rad`` (so the
  carry's lag is not integrated). The stand-in so closes the loop on its own tracking, as a VLA
  correcting from images would; the error is taken against the biased target, so the trim does
  not undo the imperfection model's bias. It is frozen once the head is in the hole (the hole
  guides the peg; integrating contact-induced offsets would only press the peg against a wall).
- Progress is judged on the peg, not on the TCP: the push starts once the peg's head and centre
  are within ``align_tol_m`` of the hole axis and the head is not swinging through it (moved
  less than ``settle_m`` since the last chunk: the adaptor's VIC swung it through the tolerance
  and onto the box face), or once ``align_max_steps`` ran out.
- Via points deadlock: with a tight ``pre_insert`` tolerance (1 cm) the sagging TCP never
  reached it, while the chunk's predicted rows did and turned to ``align`` (2 cm further on):
  the rows cancelled and the arm stood still for 20 steps. ``pre_insert`` is a via point (2 cm).
- Turn overshoot: predicting 30 % of each rotation row per step (``tracking_gain``) commanded
  too much turn per chunk as the turn converged; pd_ee_delta_pose makes ~45 %, and the peg
  overshot by 1.5 deg (7 mm at the head) into the face. ``rot_tracking_gain`` = 0.4.
- Time: both controllers make only 30-50 % of a row per env step, so grasping and carrying take
  40-65 of the 100 steps, most of it turning the peg (up to ~85 deg of yaw at <= 0.08 rad per
  row). The turn to the carrying orientation starts at the lift, the align stand-off is close to
  the face (``align_gap_m``) and the push speeds up once the head is in the hole
  (``insert_fast_step_m``; a push stalled at the face at 1.2 cm per row is ~15-25 N under the
  stiff baseline, below the 30 N limit).
- ``max_rot_step_rad`` stays 0.08: 0.1 (pd_ee_delta_pose's own limit) turned the peg faster in
  the baseline but sent the adaptor's VIC unstable in free motion on more seeds; 0.04 kept the
  VIC stable but the baseline then descended onto the peg before the gripper had turned.

Measured (clean, seeds 0-9): baseline 10/10 (66-96 steps); adaptor 6/10: three episodes diverge
in free motion before the grasp (the VIC, not the stand-in) and one runs out of time turning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.maniskill.base import (
    PoseScriptedPolicy,
    PoseWaypoint,
    carry_target,
    grasp_rotation,
)
from compliantvla.rotations import orientation_error, rotvec_to_mat

ALIGN, INSERT = 5, 6  # stage indices of the waypoints below


def _clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (max_norm / n) if n > max_norm else v


@dataclass
class PegInsertionPolicy(PoseScriptedPolicy):
    name: str = "scripted-T1"
    free_step_m: float = 0.05
    max_rot_step_rad: float = 0.08  # see the module docstring (0.1 destabilises the adaptor's VIC)
    rot_tracking_gain: float | None = 0.4  # less turn commanded per chunk: no overshoot at the hole
    insert_step_m: float = 0.012  # per env step until the head is in the hole ...
    insert_fast_step_m: float = 0.02  # ... and once it is ``guided_m`` deep (the hole guides it)
    guided_m: float = 0.01
    grasp_below_centre_m: float = 0.005  # TCP this far below the peg axis at the grasp
    pre_insert_gap_m: float = 0.03  # head this far outside the box face before aligning
    align_gap_m: float = 0.01  # head this far outside the face while it is servoed onto the axis
    align_tol_m: float = 0.0022  # head and centre this close to the hole axis: push
    settle_m: float = 0.005  # ... and moved less than this across the axis since the last chunk
    align_max_steps: int = 30
    insert_past_m: float = 0.01  # push target: head this far past the hole centre
    trim_gain: float = 0.6  # fraction of the TCP error (across the axis; rotation) added per chunk
    trim_max_m: float = 0.015
    trim_max_rad: float = 0.1
    # integrate only this close to the axis and the carrying orientation (not the carry's lag)
    trim_window_m: float = 0.01
    trim_window_rad: float = 0.05

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: tuple[np.ndarray, np.ndarray] | None = None
        self._peg0: tuple[np.ndarray, np.ndarray] | None = None
        self._trim_m = np.zeros(3)
        self._trim_rot = np.zeros(3)  # rotation vector, base frame: target = exp(trim) @ target
        self._aligned = False
        self._head_prev: np.ndarray | None = None  # the peg head in the hole frame at the last chunk

    def plan(self, obs) -> list[PoseWaypoint]:
        pv = obs.privileged
        half_len = float(pv["peg_half_size_m"][0])
        peg_p, peg_r = pv["peg_pos"], pv["peg_rot"]
        if self._grasp is None:
            # fixed from the first view: on the tail half, clear of the head that goes in
            offset = max(0.05, half_len / 2 + 0.01)  # ManiSkill's MP solution's grasp offset
            g_pos = peg_p - offset * peg_r[:, 0]
            g_pos[2] = max(peg_p[2] - self.grasp_below_centre_m, pv["table_z"] + 0.008)
            self._grasp = (g_pos, grasp_rotation(peg_r[:, 1], obs.ee_rot_base))
            self._peg0 = (peg_p.copy(), peg_r.copy())
        g_pos, g_rot = self._grasp
        # obj_T_tcp: measured once the peg is held (stage >= 4), else the planned grasp
        if self.stage >= 4:
            ref = (peg_p, peg_r, obs.ee_pos_base_m, obs.ee_rot_base)
        else:
            ref = (*self._peg0, g_pos, g_rot)
        goal_p, goal_r = pv["goal_pos"], pv["goal_rot"]
        axis = goal_r[:, 0]
        across = np.eye(3) - np.outer(axis, axis)

        def at(depth_m: float) -> tuple[np.ndarray, np.ndarray]:
            # TCP pose with the peg on the goal axis, its head ``depth_m`` short of the hole centre
            return carry_target(goal_p - depth_m * axis, goal_r, *ref)

        pre_p, pre_r = at(half_len + self.pre_insert_gap_m)
        near_p, near_r = at(half_len + self.align_gap_m)
        in_p, in_r = at(-self.insert_past_m)

        # where the peg is relative to the hole axis (hole frame: x along the axis)
        hole_p, hole_r = pv["hole_pos"], pv["hole_rot"]
        head_h = hole_r.T @ (peg_p + half_len * peg_r[:, 0] - hole_p)
        centre_h = hole_r.T @ (peg_p - hole_p)
        head_in = head_h[0] > -half_len + 0.005  # past the box face
        if self.stage >= ALIGN and not head_in:
            err = across @ (near_p + self.bias_m - obs.ee_pos_base_m)  # near_p and in_p share the axis line
            rot_err = orientation_error(near_r, obs.ee_rot_base)  # near_r == in_r
            if np.linalg.norm(err) < self.trim_window_m:
                self._trim_m = _clip_norm(self._trim_m + self.trim_gain * err, self.trim_max_m)
            if np.linalg.norm(rot_err) < self.trim_window_rad:
                self._trim_rot = _clip_norm(self._trim_rot + self.trim_gain * rot_err, self.trim_max_rad)
        tol = self.align_tol_m
        # on the axis and not swinging through it (the head moved less than ``settle_m`` since the
        # last chunk): the adaptor's VIC swung the head through the tolerance onto the box face
        moved = np.inf if self._head_prev is None else np.abs(head_h[1:] - self._head_prev[1:]).max()
        settled = moved < self.settle_m
        self._head_prev = head_h
        on_axis = np.all(np.abs(head_h[1:]) < tol) and np.all(np.abs(centre_h[1:]) < tol)
        self._aligned = bool(on_axis and settled)

        trim, trim_r = self._trim_m, rotvec_to_mat(self._trim_rot)
        up = np.array([0.0, 0.0, 0.05])
        open_, close = -1.0, 1.0
        fs = self.free_step_m
        return [
            PoseWaypoint(
                pos=g_pos + up, rot=g_rot, step_m=fs, tol_m=0.02, gripper=open_, name="above", max_steps=20
            ),
            PoseWaypoint(
                pos=g_pos, rot=g_rot, step_m=0.03, tol_m=0.006, gripper=open_, name="descend", max_steps=15
            ),
            PoseWaypoint(
                pos=g_pos, rot=g_rot, step_m=0.01, tol_m=-1.0, gripper=close, name="grasp", max_steps=5
            ),
            # already turning to the carrying orientation: the turn is the slowest part of the carry
            PoseWaypoint(
                pos=g_pos + up, rot=pre_r, step_m=fs, tol_m=0.03, gripper=close, name="lift", max_steps=5
            ),
            # a via point only (tol 2 cm): see "Via points deadlock" in the module docstring
            PoseWaypoint(
                pos=pre_p, rot=pre_r, step_m=fs, tol_m=0.02, gripper=close, name="pre_insert", max_steps=40
            ),
            # tol -1: left on the peg's alignment (advance_stage) or after align_max_steps
            PoseWaypoint(
                pos=near_p + trim,
                rot=trim_r @ near_r,
                step_m=0.01,
                tol_m=-1.0,
                gripper=close,
                name="align",
                max_steps=self.align_max_steps,
            ),
            PoseWaypoint(
                pos=in_p + trim,
                rot=trim_r @ in_r,
                step_m=self.insert_fast_step_m
                if head_h[0] > -half_len + self.guided_m
                else self.insert_step_m,
                tol_m=0.002,
                gripper=close,
                surface_normal=axis,
                name="insert",
                max_steps=60,
            ),
        ]

    def advance_stage(self, waypoints: list[PoseWaypoint], pos: np.ndarray) -> None:
        super().advance_stage(waypoints, pos)
        if self.stage == ALIGN and self._aligned:  # ``plan`` measured the peg on the axis
            self.stage, self.stage_steps = INSERT, 0
