"""R1: "push the heavy box to the target position" (the paper's real-world pushing task).

A 3 kg box (12 x 12 x 10 cm) rests on the table (friction 0.35 against the table's 0.4: MuJoCo takes
the larger, 0.4, so ~12 N to slide it); a target region lies 15-20 cm beyond it, away from the
robot, within 0.1 rad of the box face's normal. Success: the box centre within 2 cm of the
target centre (in the table plane) while upright. Failure: the box tips (its up axis more than 25
degrees from vertical). The seed randomises the box and target positions.
"""

from __future__ import annotations

import mujoco
import numpy as np

from compliantvla.envs.mujoco.scene import REFERENCE_MASS_KG, TABLE_TOP_Z_M, FrankaScene
from compliantvla.formats import ImpedanceRange, TaskSpec

BOX_HALF_M = np.array([0.06, 0.06, 0.05])
BOX_MASS_KG = 3.0
SUCCESS_RADIUS_M = 0.02
TIP_ANGLE_DEG = 25.0


class PushBox(FrankaScene):
    """R1. Privileged state for stand-ins: box pose, target, box half sizes."""

    task = TaskSpec(
        task_id="R1",
        instruction="push the heavy box to the target position",
        max_env_steps=500,
        control_hz=20.0,
        physics_hz=1000.0,
        impedance_range=ImpedanceRange(800.0, 2000.0),
        notes="3 kg box, table friction 0.4; paper: pushing stiffness 800-1000 N/m",
        motion_axis_role="transmit",
        reference_mass_kg=REFERENCE_MASS_KG,
        rotation_scale="none",
    )

    def build(self, spec: mujoco.MjSpec) -> None:
        spec.add_material(name="box_mat", rgba=[0.2, 0.35, 0.75, 1])
        spec.add_material(name="target_mat", rgba=[0.1, 0.8, 0.2, 0.6])
        box = spec.worldbody.add_body(name="box", pos=[0.45, 0, TABLE_TOP_Z_M + BOX_HALF_M[2]])
        box.add_freejoint(name="box_free")
        box.add_geom(
            name="box_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=BOX_HALF_M.tolist(),
            mass=BOX_MASS_KG,
            friction=[0.35, 0.005, 0.0001],
            material="box_mat",
        )
        tgt = spec.worldbody.add_body(name="target", pos=[0.62, 0, TABLE_TOP_Z_M + 0.0005], mocap=True)
        tgt.add_geom(
            name="target_geom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[SUCCESS_RADIUS_M * 2, 0.0005, 0],
            contype=0,
            conaffinity=0,
            material="target_mat",
        )

    def reset_task(self, rng: np.random.Generator) -> None:
        m, d = self.model, self.data
        jnt = m.joint("box_free")
        adr = m.jnt_qposadr[jnt.id]
        box_xy = np.array([0.42 + rng.uniform(-0.03, 0.03), rng.uniform(-0.08, 0.08)])
        yaw = rng.uniform(-0.1, 0.1)
        d.qpos[adr : adr + 3] = [box_xy[0], box_xy[1], TABLE_TOP_Z_M + BOX_HALF_M[2]]
        d.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        # The target lies ahead of the box's far face, within 0.1 rad of its normal.
        dist = rng.uniform(0.15, 0.2)
        ang = yaw + rng.uniform(-0.1, 0.1)
        self._target_xy = box_xy + dist * np.array([np.cos(ang), np.sin(ang)])
        d.mocap_pos[m.body("target").mocapid[0]] = [*self._target_xy, TABLE_TOP_Z_M + 0.0005]
        self._box_body = m.body("box").id

    def box_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.xpos[self._box_body].copy(), self.data.xmat[self._box_body].reshape(3, 3).copy()

    def _tilt_deg(self) -> float:
        _, rot = self.box_pose()
        return float(np.degrees(np.arccos(np.clip(rot[2, 2], -1.0, 1.0))))

    def box_error_m(self) -> float:
        pos, _ = self.box_pose()
        return float(np.linalg.norm(pos[:2] - self._target_xy))

    def success(self) -> bool:
        return self.box_error_m() <= SUCCESS_RADIUS_M and self._tilt_deg() < TIP_ANGLE_DEG

    def failure(self) -> str | None:
        tilt = self._tilt_deg()
        return f"box tipped ({tilt:.0f} deg)" if tilt >= TIP_ANGLE_DEG else None

    def privileged(self) -> dict:
        pos, rot = self.box_pose()
        return {
            "box_pos": pos,
            "box_rot": rot,
            "box_half": BOX_HALF_M.copy(),
            "target_xy": self._target_xy.copy(),
            "table_z": TABLE_TOP_Z_M,
        }

    def task_metrics(self) -> dict:
        return {"box_error_m": self.box_error_m(), "box_tilt_deg": self._tilt_deg()}
