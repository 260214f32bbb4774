"""Stand-in for R1 (push the heavy box): go behind the box, lower the closed fingers to the table,
push along the box-to-target line, back off. Closed-loop on the box pose at every chunk."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import ScriptedPolicy, Waypoint

FINGERTIP_BELOW_TCP_M = 0.009  # finger pads reach this far past the TCP
FINGER_RADIUS_M = 0.012


@dataclass
class PushBoxPolicy(ScriptedPolicy):
    name: str = "scripted-R1"
    push_step_m: float = 0.01  # 20 cm/s
    clearance_m: float = 0.003

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._u2: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        pv = obs.privileged
        box = pv["box_pos"]
        target = pv["target_xy"]
        half = float(pv["box_half"][0])
        to_target = target - box[:2]
        dist = float(np.linalg.norm(to_target))
        if self._u2 is None:
            self._u2 = to_target / max(dist, 1e-6)
        # Steer toward the target while the box is well short of it; never flip the push direction
        # (a box that slid past the target is not chased around).
        along = float(to_target @ self._u2)
        if along > 0.03:
            self._u2 = to_target / dist
        u2 = self._u2
        u = np.array([u2[0], u2[1], 0.0])
        z_push = pv["table_z"] + FINGERTIP_BELOW_TCP_M + self.clearance_m
        behind = np.array([*(box[:2] - u2 * (half + FINGER_RADIUS_M + 0.05)), z_push])
        done = along <= 0.008
        push_goal = np.array([*(target - u2 * (half + FINGER_RADIUS_M)), z_push])
        return [
            Waypoint(pos=behind + [0, 0, 0.13], step_m=0.02, tol_m=0.01, name="above"),
            Waypoint(pos=behind, step_m=0.008, tol_m=0.006, surface_normal=np.array([0, 0, -1.0]), name="descend",
                     max_steps=40),
            Waypoint(pos=push_goal if not done else push_goal - 0.02 * u, step_m=self.push_step_m, tol_m=0.004,
                     surface_normal=u, name="push", max_steps=220),
            Waypoint(pos=push_goal - 0.06 * u + [0, 0, 0.1], step_m=0.01, tol_m=0.01, name="retreat"),
        ]
