"""Stand-in for T1 (ManiSkill PegInsertionSide-v1): grasp the peg's tail half from above, lift,
carry it onto the hole's axis head first, refine there, push it in along the axis.

Privileged state (base frame, from ``ManiSkillEnv.privileged``): ``peg_pos/rot`` (peg centre; its
x axis runs tail -> orange head), ``goal_pos/rot`` (the peg pose with its head at the hole centre;
x = the insertion direction), ``peg_half_size_m`` (half length, radius, radius).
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


@dataclass
class PegInsertionPolicy(PoseScriptedPolicy):
    name: str = "scripted-T1"
    free_step_m: float = 0.05
    insert_step_m: float = 0.01
    grasp_below_centre_m: float = 0.005  # TCP this far below the peg axis at the grasp
    pre_insert_gap_m: float = 0.03  # head this far outside the box before the push
    insert_past_m: float = 0.01  # push target: head this far past the hole centre

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: tuple[np.ndarray, np.ndarray] | None = None
        self._peg0: tuple[np.ndarray, np.ndarray] | None = None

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

        def at(depth_m: float) -> tuple[np.ndarray, np.ndarray]:
            # TCP pose with the peg on the goal axis, its head ``depth_m`` short of the hole centre
            return carry_target(goal_p - depth_m * axis, goal_r, *ref)

        pre_p, pre_r = at(half_len + self.pre_insert_gap_m)
        near_p, near_r = at(half_len + 0.005)
        in_p, in_r = at(-self.insert_past_m)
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
            PoseWaypoint(
                pos=g_pos + up, rot=g_rot, step_m=fs, tol_m=0.03, gripper=close, name="lift", max_steps=5
            ),
            PoseWaypoint(
                pos=pre_p, rot=pre_r, step_m=fs, tol_m=0.01, gripper=close, name="pre_insert", max_steps=40
            ),
            PoseWaypoint(
                pos=near_p, rot=near_r, step_m=0.006, tol_m=0.0015, gripper=close, name="align", max_steps=15
            ),
            PoseWaypoint(
                pos=in_p,
                rot=in_r,
                step_m=self.insert_step_m,
                tol_m=0.002,
                gripper=close,
                surface_normal=axis,
                name="insert",
                max_steps=60,
            ),
        ]
