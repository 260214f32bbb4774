"""R2: "wipe the whiteboard and clean the mark" (the paper's real-world wiping task).

A whiteboard lies on the table; a marker stroke on it is a grid of small patches (1 x 1 cm). The
robot holds an eraser (a 6 x 4 cm pad rigidly held between the fingers, so the wrist F/T sensor
sees the wiping wrench). A patch is cleaned when the eraser pad passes over it while pressing on
the board (> 0.5 N normal force); cleaned patches turn invisible. Success: >= 90 % cleaned.
The seed randomises the board position and the mark's position on it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from compliantvla.envs.mujoco.scene import REFERENCE_MASS_KG, TABLE_TOP_Z_M, FrankaScene
from compliantvla.formats import ImpedanceRange, TaskSpec

BOARD_HALF_M = np.array([0.2, 0.15, 0.005])
MARK_CELLS = (12, 4)  # patches along x, y
PATCH_M = 0.01
ERASER_HALF_M = np.array([0.03, 0.02, 0.01])
CLEAN_FORCE_N = 0.5
SUCCESS_FRACTION = 0.9
CHECK_EVERY_TICKS = 5  # the wipe check every 5 ms: the eraser moves < 5 mm between checks


class WipeBoard(FrankaScene):
    """R2. Privileged state for stand-ins: board top height, patch centres, cleaned mask."""

    task = TaskSpec(
        task_id="R2",
        instruction="wipe the whiteboard and clean the mark",
        max_env_steps=400,
        control_hz=20.0,
        physics_hz=1000.0,
        impedance_range=ImpedanceRange(300.0, 1500.0),
        notes="whiteboard wiping with a hand-held eraser; paper: wiping stiffness 400-600 N/m",
        reference_mass_kg=REFERENCE_MASS_KG,
        rotation_scale="none",
    )

    def build(self, spec: mujoco.MjSpec) -> None:
        spec.add_material(name="board_mat", rgba=[0.95, 0.95, 0.97, 1])
        spec.add_material(name="mark_mat", rgba=[0.05, 0.1, 0.6, 1])
        spec.add_material(name="eraser_mat", rgba=[0.15, 0.15, 0.15, 1])
        board = spec.worldbody.add_body(
            name="board", pos=[0.5, 0, TABLE_TOP_Z_M + BOARD_HALF_M[2]], mocap=True
        )
        board.add_geom(
            name="board_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=BOARD_HALF_M.tolist(),
            friction=[0.3, 0.005, 0.0001],
            material="board_mat",
        )
        nx, ny = MARK_CELLS
        for i in range(nx * ny):
            board.add_geom(
                name=f"mark_{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[PATCH_M / 2 * 0.95, PATCH_M / 2 * 0.95, 0.0003],
                pos=[0, 0, BOARD_HALF_M[2] + 0.0003],
                contype=0,
                conaffinity=0,
                material="mark_mat",
            )
        # The eraser pad, held between the (closed) fingers: part of the hand, so the F/T sensor carries it.
        hand = spec.body("hand")
        hand.add_geom(
            name="eraser",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=ERASER_HALF_M.tolist(),
            pos=[0, 0, 0.1034 + ERASER_HALF_M[2] * 0.2],
            mass=0.05,
            friction=[0.3, 0.005, 0.0001],
            material="eraser_mat",
        )

    def reset_task(self, rng: np.random.Generator) -> None:
        m, d = self.model, self.data
        board_xy = np.array([0.5 + rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05)])
        d.mocap_pos[m.body("board").mocapid[0]] = [*board_xy, TABLE_TOP_Z_M + BOARD_HALF_M[2]]
        nx, ny = MARK_CELLS
        centre = board_xy + rng.uniform([-0.05, -0.05], [0.05, 0.05])
        gx = (np.arange(nx) - (nx - 1) / 2) * PATCH_M
        gy = (np.arange(ny) - (ny - 1) / 2) * PATCH_M
        xy = np.array([(centre[0] + x, centre[1] + y) for x in gx for y in gy])
        self._patch_xy = xy
        self._patch_geoms = np.array([m.geom(f"mark_{i}").id for i in range(nx * ny)])
        m.geom_pos[self._patch_geoms, 0] = xy[:, 0] - board_xy[0]
        m.geom_pos[self._patch_geoms, 1] = xy[:, 1] - board_xy[1]
        m.geom_rgba[self._patch_geoms] = [0.05, 0.1, 0.6, 1.0]
        self._cleaned = np.zeros(nx * ny, dtype=bool)
        self._eraser = m.geom("eraser").id
        self._board = m.geom("board_geom").id
        self._board_top_z = TABLE_TOP_Z_M + 2 * BOARD_HALF_M[2]
        self._tick_count = 0
        self._f6 = np.zeros(6)

    def on_episode_start(self) -> None:
        self._cleaned[:] = False
        self.model.geom_rgba[self._patch_geoms, 3] = 1.0

    def _eraser_normal_force(self) -> float:
        m, d = self.model, self.data
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 == self._eraser and c.geom2 == self._board) or (
                c.geom2 == self._eraser and c.geom1 == self._board
            ):
                mujoco.mj_contactForce(m, d, i, self._f6)
                total += abs(self._f6[0])
        return total

    def fused_block_ticks(self, remaining: int) -> int:
        return min(remaining, CHECK_EVERY_TICKS - self._tick_count % CHECK_EVERY_TICKS)

    def after_ticks(self, n: int) -> None:
        # the block ended on a check tick (fused_block_ticks): the n - 1 before it only count
        if n:
            self._tick_count += n - 1
            self.after_tick()

    def after_tick(self) -> None:
        self._tick_count += 1
        if self._tick_count % CHECK_EVERY_TICKS:
            return
        if self._eraser_normal_force() < CLEAN_FORCE_N:
            return
        d = self.data
        pos = d.geom_xpos[self._eraser]
        rot = d.geom_xmat[self._eraser].reshape(3, 3)
        local = (self._patch_xy - pos[:2]) @ rot[:2, :2]  # patch centres in the pad's frame (xy)
        under = (np.abs(local[:, 0]) <= ERASER_HALF_M[0]) & (np.abs(local[:, 1]) <= ERASER_HALF_M[1])
        new = under & ~self._cleaned
        if new.any():
            self._cleaned |= new
            self.model.geom_rgba[self._patch_geoms[new], 3] = 0.0

    def cleaned_fraction(self) -> float:
        return float(self._cleaned.mean())

    def success(self) -> bool:
        return self.cleaned_fraction() >= SUCCESS_FRACTION

    def privileged(self) -> dict:
        return {
            "patch_xy": self._patch_xy.copy(),
            "cleaned": self._cleaned.copy(),
            "board_top_z": self._board_top_z,
            "eraser_half": ERASER_HALF_M.copy(),
        }

    def task_metrics(self) -> dict:
        return {"cleaned_fraction": self.cleaned_fraction()}
