"""Stand-in for T2 (ManiSkill PlugCharger-v1): grasp the charger's base from above, lift, carry it
to 5 cm in front of the receptacle on the goal axis, refine there, push the plug in.

Privileged state (base frame): ``charger_pos/rot`` (the charger's pose; x runs from the base to
the prongs), ``charger_base_pos`` (the base's centre), ``charger_base_half_size_m``, ``goal_pos/rot``
(the charger pose when plugged). Success needs 5 mm and 0.2 rad; the prongs have 0.5 mm of
clearance per side, so only the clean stand-in is expected to plug reliably.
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
class PlugChargerPolicy(PoseScriptedPolicy):
    name: str = "scripted-T2"
    free_step_m: float = 0.02
    insert_step_m: float = 0.005
    pre_insert_m: float = 0.05  # stand-off in front of the receptacle (the MP solution's)
    insert_past_m: float = 0.003

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: tuple[np.ndarray, np.ndarray] | None = None
        self._obj0: tuple[np.ndarray, np.ndarray] | None = None

    def plan(self, obs) -> list[PoseWaypoint]:
        pv = obs.privileged
        c_p, c_r = pv["charger_pos"], pv["charger_rot"]
        if self._grasp is None:
            g_pos = pv["charger_base_pos"].copy()
            g_pos[2] = max(g_pos[2], pv["table_z"] + 0.008)
            self._grasp = (g_pos, grasp_rotation(c_r[:, 1], obs.ee_rot_base))
            self._obj0 = (c_p.copy(), c_r.copy())
        g_pos, g_rot = self._grasp
        if self.stage >= 4:
            ref = (c_p, c_r, obs.ee_pos_base_m, obs.ee_rot_base)
        else:
            ref = (*self._obj0, g_pos, g_rot)
        goal_p, goal_r = pv["goal_pos"], pv["goal_rot"]
        axis = goal_r[:, 0]

        def at(back_m: float) -> tuple[np.ndarray, np.ndarray]:
            return carry_target(goal_p - back_m * axis, goal_r, *ref)

        pre_p, pre_r = at(self.pre_insert_m)
        near_p, near_r = at(0.015)
        in_p, in_r = at(-self.insert_past_m)
        up = np.array([0.0, 0.0, 0.06])
        open_, close = -1.0, 1.0
        fs = self.free_step_m
        return [
            PoseWaypoint(
                pos=g_pos + up, rot=g_rot, step_m=fs, tol_m=0.01, gripper=open_, name="above", max_steps=30
            ),
            PoseWaypoint(
                pos=g_pos, rot=g_rot, step_m=0.012, tol_m=0.004, gripper=open_, name="descend", max_steps=20
            ),
            PoseWaypoint(
                pos=g_pos, rot=g_rot, step_m=0.01, tol_m=-1.0, gripper=close, name="grasp", max_steps=5
            ),
            PoseWaypoint(
                pos=g_pos + up, rot=g_rot, step_m=fs, tol_m=0.02, gripper=close, name="lift", max_steps=10
            ),
            PoseWaypoint(
                pos=pre_p, rot=pre_r, step_m=fs, tol_m=0.006, gripper=close, name="pre_insert", max_steps=50
            ),
            PoseWaypoint(
                pos=near_p, rot=near_r, step_m=0.005, tol_m=0.001, gripper=close, name="align", max_steps=30
            ),
            PoseWaypoint(
                pos=in_p,
                rot=in_r,
                step_m=self.insert_step_m,
                tol_m=0.001,
                gripper=close,
                surface_normal=axis,
                name="insert",
                max_steps=80,
            ),
        ]
