"""Stand-in for R2 (wipe the whiteboard): hold the eraser, lower it onto the board, wipe the mark
in overlapping strokes, lift. Closed-loop on the remaining mark: a further pass covers what is left."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import ScriptedPolicy, Waypoint

PAD_BELOW_TCP_M = 0.012  # eraser pad surface past the TCP
DOWN = np.array([0.0, 0.0, -1.0])


@dataclass
class WipeBoardPolicy(ScriptedPolicy):
    name: str = "scripted-R2"
    press_m: float = 0.004
    stroke_step_m: float = 0.01
    margin_m: float = 0.02
    row_spacing_m: float = 0.025
    max_passes: int = 2

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._plan: list[Waypoint] | None = None
        self._passes = 0

    def _pass(self, patch_xy: np.ndarray, z_surface: float) -> list[Waypoint]:
        lo = patch_xy.min(0) - self.margin_m
        hi = patch_xy.max(0) + self.margin_m
        rows = np.arange(lo[1] + 0.01, hi[1] - 0.01 + 1e-9, self.row_spacing_m)
        if rows.size == 0 or rows[-1] < hi[1] - 0.015:
            rows = np.append(rows, hi[1] - 0.01)
        wps = [
            Waypoint(pos=np.array([lo[0], rows[0], z_surface + 0.08]), step_m=0.02, tol_m=0.01, name="above"),
            Waypoint(
                pos=np.array([lo[0], rows[0], z_surface]),
                step_m=0.006,
                tol_m=0.006,
                surface_normal=DOWN,
                press_m=self.press_m,
                name="descend",
                max_steps=30,
            ),
        ]
        for i, y in enumerate(rows):
            xs = (lo[0], hi[0]) if i % 2 == 0 else (hi[0], lo[0])
            for x in xs:
                wps.append(
                    Waypoint(
                        pos=np.array([x, y, z_surface]),
                        step_m=self.stroke_step_m,
                        tol_m=0.006,
                        surface_normal=DOWN,
                        press_m=self.press_m,
                        name="wipe",
                        max_steps=30,
                    )
                )
        wps.append(
            Waypoint(
                pos=np.array([wps[-1].pos[0], rows[-1], z_surface + 0.1]),
                step_m=0.01,
                tol_m=0.01,
                gripper=1.0,
                name="lift",
            )
        )
        return wps

    def plan(self, obs) -> list[Waypoint]:
        pv = obs.privileged
        z_surface = pv["board_top_z"] + PAD_BELOW_TCP_M  # TCP height with the pad on the board
        if self._plan is None or (self.stage >= len(self._plan) and self._passes < self.max_passes):
            remaining = pv["patch_xy"][~pv["cleaned"]]
            if remaining.size == 0 and self._plan is not None:
                return self._plan
            self._plan = self._pass(remaining if remaining.size else pv["patch_xy"], z_surface)
            self._passes += 1
            self.stage = 0
            self.stage_steps = 0
        return self._plan
