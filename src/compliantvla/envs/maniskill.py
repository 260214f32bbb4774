"""ManiSkill3 backend: T1 (PegInsertionSide-v1), T2 (PlugCharger-v1), T2b (AssemblingKits-v1).

One ``ManiSkillEnv`` wraps one ManiSkill gym env (``num_envs=1``, CPU PhysX) and implements our
``Env`` protocol. ManiSkill and torch are imported only here (and only when an env is built).

Rates: both stages run the same simulation, **sim_freq 1000 Hz, control_freq 20 Hz** (50 physics
ticks per env step), so the safety monitor samples the same physics at 1 kHz in both and the VIC
runs at the rate it is designed for. ManiSkill's default for these tasks is sim 100 Hz; the
PD drives behind ``pd_ee_delta_pose`` are integrated implicitly by PhysX and behave the same at
1 kHz. Episode lengths are the benchmark's (T1 100, T2 200, T2b 200 env steps).

Stages:

- ``step_baseline``: ManiSkill's ``pd_ee_delta_pose`` controller (the EE-delta mode VLA/RDT
  evaluations use). Our action row ``[dx, dy, dz, drx, dry, drz, gripper]`` (0.05 m / 0.5 rad
  per unit, base frame, relative to the current TCP pose; gripper -1 open .. +1 closed) becomes
  ManiSkill's normalised action: translation / 0.1 m, the rotation vector turned into the
  controller's XYZ Euler delta / 0.1 rad (ManiSkill clips it to 0.1 rad per env step: rotations
  are slower than in our convention), gripper sign flipped (ManiSkill: +1 open). The controller
  solves IK once per env step; the joint PD drives (stiffness 1000, damping 100, 100 Nm) track it.
- tick interface (adaptor): the arm's joint drives are zeroed and our torques are applied as
  joint forces (``set_qf``) before every ``scene.step()``; the fingers keep their PD drives
  (targets from the gripper command). ManiSkill disables gravity on the robot's links, so the
  controller's gravity term is 0; the mass matrix and Coriolis come from SAPIEN's Pinocchio
  model, the TCP Jacobian from ``compute_single_link_local_jacobian`` rotated into the base frame
  (``get_link_jacobian`` does not match finite differences).

Wrist wrench (there is no F/T sensor in ManiSkill): the net **contact** wrench that everything else
exerts on the set {panda_hand, panda_leftfinger, panda_rightfinger, the task object while both
fingers touch it}, summed from PhysX contact impulses of the last physics step / dt. Force [N] in
the robot base frame; torque [Nm] about the hand flange (the ``panda_hand`` link origin), base
frame. Same convention as our MuJoCo scenes: the force the environment applies on the end effector,
free space reads 0 (no gravity term: contacts only). Finger-object contacts of a grasp are internal
to the set and cancel; the grasped object's weight is not in it (it rests on the fingers).

Frames: the robot base frame is the Panda's root link (ManiSkill places it at world (-0.615, 0, 0),
unrotated). Every position, rotation and wrench this env reports, privileged state included, is in
that frame.

Observation images (only when built with ``render=True``; otherwise ``obs_mode="none"`` and no
camera is ever rendered): ``"wrist"`` = ManiSkill's ``hand_camera`` and ``"overview"`` = the task's
``base_camera`` (128x128 RGB, upright), which is what an RDT-style client sends as its exterior
image, with ``joint_pos_rad`` (7) and ``state[6]`` (first finger) as its proprio.

Needs a Vulkan device even without rendering (SAPIEN creates its render system at import/setup):
on Debian 12 the lavapipe driver from bookworm-backports (``mesa-vulkan-drivers`` >= 25).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from compliantvla.formats import ImpedanceRange, Observation, RobotState, TaskSpec, row_deltas
from compliantvla.rotations import cross3, mat_to_rotvec, rotvec_to_xyz_euler

# SAPIEN's pinocchio wrapper (mass matrix, Coriolis: called every tick) and ManiSkill's agent emit
# numpy-2 / pinocchio deprecation warnings on every call: ~150 per env step, which costs time.
for _module in ("sapien.wrapper.pinocchio_model", "mani_skill.agents.base_agent"):
    warnings.filterwarnings("ignore", category=DeprecationWarning, module=_module)

SIM_FREQ_HZ = 1000.0
CONTROL_FREQ_HZ = 20.0
MS_POS_SCALE_M = 0.1  # pd_ee_delta_pose: normalised translation 1 = 0.1 m
MS_ROT_SCALE_RAD = 0.1  # pd_ee_delta_pose: normalised rotation 1 = 0.1 rad
FINGER_OPEN_M = 0.04
FINGER_CLOSED_M = -0.01  # ManiSkill's gripper target range (it squeezes past contact)
HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
ARM_DOF = 7


@dataclass(frozen=True)
class ManiSkillTaskDef:
    """A ManiSkill task under our protocol: its gym id, spec and the object the gripper carries."""

    env_id: str
    spec: TaskSpec
    object_attr: str  # attribute of the ManiSkill env holding the manipulated actor
    asset_dir: str | None = None  # under ``mani_skill.utils.download_asset``'s data dir, if needed


def _spec(task_id: str, instruction: str, steps: int, notes: str, lo: float, hi: float) -> TaskSpec:
    return TaskSpec(
        task_id=task_id,
        instruction=instruction,
        max_env_steps=steps,
        control_hz=CONTROL_FREQ_HZ,
        physics_hz=SIM_FREQ_HZ,
        impedance_range=ImpedanceRange(lo, hi),
        benchmark="maniskill",
        notes=notes,
        motion_axis_role="free",
        # PhysX: scripts/first_touch.py T1 adaptor 0-3 0 found one first touch (289 N at 42 cm/s,
        # m_eff 1.9 kg): k = F^2 / (v^2 m) = 2.5e5 N/m; one sample, see docs/RESULTS.md
        contact_stiffness_n_per_m=2.5e5,
        # Free motion at pd_ee_delta_pose's pace (the stand-ins' tracking_gain 0.3 is calibrated on
        # it): the translational K scaled by M_eff / 3.5 kg (M_eff ~8.6/4.6/7.9 kg, no armature), and
        # D_o on the wrist's own inertia (0.13/0.26/0.012 kg m^2) at zeta 2.5: the unit-inertia D_o
        # was zeta ~6.5 about the tool axis (21-28 % of a turn per env step against the baseline's
        # 40 %), zeta 0.707 made 70-100 % (the stand-in's chunk loop then oscillates: 0/10).
        # Tuned on T1 clean seeds 0-9 (docs/RESULTS.md, "ManiSkill's free-motion pace").
        reference_mass_kg=3.5,
        orientation_zeta=2.5,
    )


MANISKILL_TASKS: dict[str, ManiSkillTaskDef] = {
    "T1": ManiSkillTaskDef(
        "PegInsertionSide-v1",
        _spec(
            "T1",
            "pick up the peg and insert the orange end into the box with a hole in it",
            100,
            "ManiSkill3 PegInsertionSide-v1: 3 mm clearance, box kinematic; success: peg head "
            "within 1.5 cm of the hole centre",
            300.0,
            1500.0,
        ),
        "peg",
    ),
    "T2": ManiSkillTaskDef(
        "PlugCharger-v1",
        _spec(
            "T2",
            "pick up the charger and plug it into the receptacle",
            200,
            "ManiSkill3 PlugCharger-v1: success: charger within 5 mm and 0.2 rad of the goal",
            300.0,
            1500.0,
        ),
        "charger",
    ),
    "T2b": ManiSkillTaskDef(
        "AssemblingKits-v1",
        _spec(
            "T2b",
            "pick up the misplaced shape on the board and insert it into the correct empty slot",
            200,
            "ManiSkill3 AssemblingKits-v1 (the paper's text for T2); needs the assembling_kits assets",
            300.0,
            1500.0,
        ),
        "obj",
        asset_dir="tasks/assembling_kits",
    ),
}


class ManiSkillAssetsMissingError(RuntimeError):
    """A task's assets are not on disk (ManiSkill would download them; we never do)."""


class ManiSkillVulkanError(RuntimeError):
    """SAPIEN found no usable Vulkan driver (it needs one even with ``obs_mode="none"``)."""


def _check_assets(tdef: ManiSkillTaskDef) -> None:
    if tdef.asset_dir is None:
        return
    from mani_skill import ASSET_DIR

    path = os.path.join(str(ASSET_DIR), tdef.asset_dir)
    if not os.path.isdir(path) or not os.listdir(path):
        raise ManiSkillAssetsMissingError(
            f"{tdef.spec.task_id} ({tdef.env_id}) needs ManiSkill's assets in {path}, which does not "
            f"exist or is empty. Copy them there from a machine with network access "
            f"(`python -m mani_skill.utils.download_asset {tdef.env_id}`), or set MS_ASSET_DIR."
        )


class PinocchioReads:
    """What ``robot_state`` asks of SAPIEN's ``PinocchioModel`` (``sapien/wrapper/pinocchio_model.py``):
    the same pinocchio calls on the same arguments with the wrapper's per-call work done once per
    episode (its joint-order conversion, a Python loop over the joints four times a tick; the TCP
    frame's lookups and constant action matrix; the joint reordering where the order is already
    pinocchio's), 190 -> ~70 us a tick on a 2-core box.

    One difference, on purpose: the TCP pose is pinocchio's double-precision ``SE3``; the wrapper
    round-trips it through a ``sapien.Pose``, which stores float32 (up to 7e-8 m and rad off, and
    30 us). Jacobian, mass matrix and Coriolis matrix are the wrapper's bit for bit.
    ``of`` returns None where the model has a joint that is not 1-dof (the wrapper then runs).
    """

    def __init__(self, model: Any, tcp_index: int) -> None:
        import pinocchio

        self._pin = pinocchio
        self.model, self.data = model.model, model.data
        self._qidx = np.asarray(model.QIDX, dtype=np.int64)  # q_s2p for 1-dof joints: a scatter
        self._nq = int(model.model.nq)
        s2p, p2s = np.asarray(model.index_s2p), np.asarray(model.index_p2s)
        identity = np.arange(len(s2p))
        self._s2p = None if np.array_equal(s2p, identity) else s2p  # None: no reordering to do
        self._p2s = None if np.array_equal(p2s, identity) else p2s
        frame = int(model.link_id_to_frame_index[tcp_index])
        fr = model.model.frames[frame]
        self._joint = fr.parentJoint if hasattr(fr, "parentJoint") else fr.parent  # pinocchio 3 / 2
        self._link2joint = model.model.frames[frame].placement
        self._joint_from_link = self._link2joint.toActionMatrixInverse()

    @classmethod
    def of(cls, model: Any, tcp_index: int) -> PinocchioReads | None:
        if not (np.all(np.asarray(model.NQ) == 1) and np.all(np.asarray(model.NV) == 1)):
            return None
        return cls(model, tcp_index)

    def state(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, ...]:
        """(the TCP's 4x4 pose in the base frame, its local Jacobian, M, the Coriolis matrix), as
        ``compute_forward_kinematics`` + ``get_link_pose(tcp)``, ``compute_single_link_local_jacobian``,
        ``compute_generalized_mass_matrix`` and ``compute_coriolis_matrix`` give them, called in
        that order (each overwrites pinocchio's data)."""
        pin, model, data = self._pin, self.model, self.data
        q = np.zeros(self._nq)  # q_s2p: the joints' entries, zeros elsewhere (pinocchio reads it)
        q[self._qidx] = qpos[: len(self._qidx)]
        pin.forwardKinematics(model, data, q)
        t = (data.oMi[self._joint] * self._link2joint).homogeneous
        jac = self._joint_from_link @ pin.computeJointJacobian(model, data, q, self._joint)
        mass = pin.crba(model, data, q)
        cor = pin.computeCoriolisMatrix(model, data, q, qvel if self._p2s is None else qvel[self._p2s])
        s2p = self._s2p
        if s2p is None:
            return t, jac, mass, cor
        return t, jac[:, s2p], mass[s2p, :][:, s2p], cor[s2p, :][:, s2p]


def _pose_np(pose: Any) -> tuple[np.ndarray, np.ndarray]:
    """A (batched, size 1) ManiSkill Pose -> (position (3,), rotation (3, 3)), float64."""
    t = pose.to_transformation_matrix()[0].detach().cpu().numpy().astype(np.float64)
    return t[:3, 3].copy(), t[:3, :3].copy()


class ManiSkillEnv:
    """Our ``Env`` protocol on one ManiSkill3 task (see the module docstring for conventions)."""

    # pd_ee_delta_pose tracks with joint PD drives: no Cartesian N/m gains to trace in the baseline
    baseline_gains: None = None

    def __init__(self, task_id: str, render: bool = False) -> None:
        try:
            tdef = MANISKILL_TASKS[task_id]
        except KeyError:
            raise ValueError(
                f"unknown ManiSkill task {task_id!r}; known: {sorted(MANISKILL_TASKS)}"
            ) from None
        _check_assets(tdef)
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)
        import torch

        self._torch = torch
        torch.set_num_threads(1)
        self.tdef = tdef
        self.task: TaskSpec = tdef.spec
        self._render_enabled = render
        try:
            self._gym_env = gym.make(
                tdef.env_id,
                obs_mode="rgb" if render else "none",
                control_mode="pd_ee_delta_pose",
                reward_mode="none",
                render_mode=None,
                sim_backend="cpu",
                sim_config=dict(sim_freq=int(SIM_FREQ_HZ), control_freq=int(CONTROL_FREQ_HZ)),
            )
        except RuntimeError as err:
            if "vk::" in str(err) or "vulkan" in str(err).lower():
                raise ManiSkillVulkanError(
                    f"ManiSkill/SAPIEN found no usable Vulkan device ({err}); it needs one even without "
                    "rendering. On Debian 12 install lavapipe from bookworm-backports: "
                    "`apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1` "
                    "(scripts/setup.sh does this as root)."
                ) from err
            raise
        self.u = self._gym_env.unwrapped
        self._dt_s = 1.0 / SIM_FREQ_HZ
        self._state = RobotState.zeros(ARM_DOF)
        self._torque_mode = False
        self._qf = np.zeros(9, dtype=np.float32)
        self._gripper_cmd = -1.0
        self.step_count = 0
        self._time_s = 0.0
        self._wrench = np.zeros(6)
        self._last_obs: Any = None
        self.ik_failures = 0
        self._pinched = False
        self._fk_pin: Any = None
        self._tcp_idx = 0

    # --- episode -----------------------------------------------------------------------------

    def reset(self, seed: int) -> Observation:
        self._set_torque_mode(False)
        # Rebuild the scene at every reset: without it some state survives reset (PhysX or drive
        # state after torque mode, not pinned down) and an adaptor episode depended on the ones
        # run before it (T2 seed 3: 117 steps fresh, timeout after seeds 0-2; identical with
        # reconfigure, at the same cost per episode, measured).
        obs, _ = self._gym_env.reset(seed=int(seed), options={"reconfigure": True})
        self._last_obs = obs
        u = self.u
        robot = u.agent.robot
        self._robot = robot
        self._art = robot._objs[0]
        self._pin = robot.create_pinocchio_model()  # rebuilt per reset: T1 reconfigures its scene
        names = [link.name for link in robot.links]
        self._tcp_idx = names.index("panda_hand_tcp")
        self._pin_reads = PinocchioReads.of(self._pin, self._tcp_idx)
        self._hand_idx = names.index("panda_hand")
        self._hand_ids = {robot.links_map[n]._objs[0].entity.per_scene_id for n in HAND_LINKS}
        self._lf_id = robot.links_map["panda_leftfinger"]._objs[0].entity.per_scene_id
        self._rf_id = robot.links_map["panda_rightfinger"]._objs[0].entity.per_scene_id
        obj = getattr(u, self.tdef.object_attr)
        self._obj_id = obj._objs[0].per_scene_id
        import sapien

        self._obj_body = obj._objs[0].find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
        self._obj_mass_kg = float(self._obj_body.mass) if self._obj_body is not None else 0.0
        self._pinched = False
        self._fk_pin = None
        self._base_p, self._base_r = _pose_np(robot.pose)
        self._gravity_base = self._base_r.T @ np.asarray(u.sim_config.scene_config.gravity, dtype=np.float64)
        self._gripper_cmd = float("nan")  # the first apply() always sets the finger targets
        self._qf[:] = 0.0
        self._wrench[:] = 0.0
        self.step_count = 0
        self._time_s = 0.0
        self.ik_failures = 0
        return self.observe()

    def forward_kinematics(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``fk(q) -> (base_p_tcp [m], base_R_tcp)`` of this Panda (for RDT's joint-space actions)."""
        if self._fk_pin is None:
            self._fk_pin = self.u.agent.robot.create_pinocchio_model()
        q = np.full(9, FINGER_OPEN_M)
        q[:ARM_DOF] = np.asarray(q_rad, dtype=np.float64)[:ARM_DOF]
        self._fk_pin.compute_forward_kinematics(q)
        t = self._fk_pin.get_link_pose(self._tcp_idx).to_transformation_matrix()
        return t[:3, 3].astype(np.float64), t[:3, :3].astype(np.float64)

    def task_metrics(self) -> dict[str, Any]:
        """Per-episode extras for the results: env steps on which pd_ee_delta_pose's IK failed."""
        return {"ik_failures": int(self.ik_failures)}

    def success(self) -> bool:
        return bool(self.u.evaluate()["success"][0])

    def failure(self) -> str | None:
        return None

    # --- frames ------------------------------------------------------------------------------

    def _to_base(self, pose: Any) -> tuple[np.ndarray, np.ndarray]:
        p, r = _pose_np(pose)
        rt = self._base_r.T
        return rt @ (p - self._base_p), rt @ r

    def privileged(self) -> dict[str, Any]:
        """Task state for stand-in policies, base frame: ``<name>_pos`` (3,), ``<name>_rot`` (3, 3)."""
        u = self.u
        out: dict[str, Any] = {"task_id": self.task.task_id}
        poses: dict[str, Any] = {}
        if self.task.task_id == "T1":
            poses = {"peg": u.peg.pose, "goal": u.goal_pose, "hole": u.box_hole_pose}
            out["peg_half_size_m"] = u.peg_half_sizes[0].cpu().numpy().astype(np.float64)
            out["hole_radius_m"] = float(u.box_hole_radii[0])
        elif self.task.task_id == "T2":
            poses = {"charger": u.charger.pose, "goal": u.goal_pose, "charger_base": u.charger_base_pose}
            out["charger_base_half_size_m"] = np.array(u._base_size, dtype=np.float64)
        elif self.task.task_id == "T2b":
            poses = {"obj": u.obj.pose}
            goal_world = u.goal_pos[0].cpu().numpy().astype(np.float64)
            out["goal_pos"] = self._base_r.T @ (goal_world - self._base_p)
        for key, pose in poses.items():
            out[f"{key}_pos"], out[f"{key}_rot"] = self._to_base(pose)
        out["table_z"] = -float(self._base_p[2])
        return out

    # --- tick interface (adaptor path) ---------------------------------------------------------

    def _set_torque_mode(self, on: bool) -> None:
        """Zero the arm's joint drives (torque control) or restore the controller's PD drives."""
        if on == self._torque_mode:
            return
        u = self.u
        arm = u.agent.controller.controllers["arm"]
        if on:
            for joint in arm.joints:
                joint.set_drive_properties(stiffness=0.0, damping=0.0, force_limit=0.0)
        else:
            arm.set_drive_property()
            self._qf[:] = 0.0
            self._art.set_qf(self._qf)
        self._torque_mode = on

    def robot_state(self) -> RobotState:
        s = self._state
        art = self._art
        qpos = np.asarray(art.get_qpos(), dtype=np.float64)
        qvel = np.asarray(art.get_qvel(), dtype=np.float64)
        reads = self._pin_reads
        if reads is not None:  # the same pinocchio calls, their per-call conversions done once
            t, jac_local, mass, coriolis = reads.state(qpos, qvel)
        else:
            pin = self._pin
            pin.compute_forward_kinematics(qpos)
            t = pin.get_link_pose(self._tcp_idx).to_transformation_matrix()
            jac_local = pin.compute_single_link_local_jacobian(qpos, self._tcp_idx)
            mass = pin.compute_generalized_mass_matrix(qpos)
            coriolis = pin.compute_coriolis_matrix(qpos, qvel)
        rot = t[:3, :3]
        s.q_rad[:] = qpos[:ARM_DOF]
        s.dq_rad_per_s[:] = qvel[:ARM_DOF]
        s.tcp_pos_base_m[:] = t[:3, 3]
        s.tcp_rot_base[:] = rot
        s.jac_base[:3] = rot @ jac_local[:3, :ARM_DOF]
        s.jac_base[3:] = rot @ jac_local[3:, :ARM_DOF]
        s.mass_matrix[:] = mass[:ARM_DOF, :ARM_DOF]
        s.coriolis_nm[:] = (coriolis @ qvel)[:ARM_DOF]
        # ManiSkill disables gravity on the robot's links; a pinched object's weight is compensated
        # as a Franka compensates the payload set with setLoad (J_com^T m g at its centre of mass)
        s.gravity_nm[:] = 0.0
        if self._pinched:
            com_base = self._base_r.T @ (self._obj_world_com() - self._base_p)
            r = com_base - s.tcp_pos_base_m
            jac_com = s.jac_base[:3] - np.cross(r, s.jac_base[3:].T).T  # v_com = v + w x r
            s.gravity_nm[:] = -jac_com.T @ (self._obj_mass_kg * self._gravity_base)
        s.wrench_base_n[:] = self._wrench
        s.gripper_opening_m = float(qpos[7] + qpos[8])
        s.time_s = self._time_s
        return s

    def _gripper_target(self, gripper: float) -> None:
        g = float(np.clip(gripper, -1.0, 1.0))
        self._gripper_cmd = g
        ctrl = self.u.agent.controller.controllers["gripper"]
        ctrl.set_action(self._torch.tensor([[-g]], dtype=self._torch.float32))

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None:
        self._set_torque_mode(True)
        self._qf[:ARM_DOF] = torque_nm
        self._qf[ARM_DOF:] = 0.0
        self._art.set_qf(self._qf)
        if gripper != self._gripper_cmd:  # also true for the NaN set at reset
            self._gripper_target(gripper)

    def _physics_step(self) -> None:
        self.u.scene.step()
        self._time_s += self._dt_s
        self._read_wrench()

    def tick(self) -> None:
        if self._torque_mode:
            self._art.set_qf(self._qf)
        self._physics_step()

    def end_step(self) -> None:
        self.step_count += 1

    def proximity_m(self, direction_base: np.ndarray) -> float | np.ndarray:
        """No proximity sensor on this backend (SAPIEN ray casts are not wired): always ``inf``."""
        d = np.asarray(direction_base)
        return math.inf if d.ndim == 1 else np.full(len(d), math.inf)

    def _read_wrench(self) -> None:
        """Net contact wrench on hand + fingers (+ the task object while pinched), base frame."""
        contacts = self.u.scene.px.get_contacts()
        hand = self._hand_ids
        obj = self._obj_id
        pinch_l = pinch_r = False
        for c in contacts:
            a, b = c.bodies[0].entity.per_scene_id, c.bodies[1].entity.per_scene_id
            if obj in (a, b):
                other = b if a == obj else a
                pinch_l |= other == self._lf_id
                pinch_r |= other == self._rf_id
        self._pinched = pinch_l and pinch_r
        group = hand | {obj} if self._pinched else hand
        self._state_hand_pos()
        f = np.zeros(3)
        tq = np.zeros(3)
        for c in contacts:
            a, b = c.bodies[0].entity.per_scene_id, c.bodies[1].entity.per_scene_id
            in_a, in_b = a in group, b in group
            if in_a == in_b:
                continue
            sign = 1.0 if in_a else -1.0  # point.impulse acts on bodies[0]
            for pt in c.points:
                imp = sign * np.asarray(pt.impulse, dtype=np.float64)
                f += imp
                tq += cross3(np.asarray(pt.position, dtype=np.float64) - self._hand_world_p, imp)
        rt = self._base_r.T
        self._wrench[:3] = rt @ f / self._dt_s
        self._wrench[3:] = rt @ tq / self._dt_s

    def _obj_world_com(self) -> np.ndarray:
        body = self._obj_body
        pose = body.entity_pose * body.cmass_local_pose
        return np.asarray(pose.p, dtype=np.float64)

    def _state_hand_pos(self) -> None:
        self._hand_world_p = np.asarray(
            self._robot.links_map["panda_hand"]._objs[0].entity_pose.p, np.float64
        )

    # --- env-step interface (baseline path) ---------------------------------------------------

    def ms_action(self, action: np.ndarray) -> np.ndarray:
        """Our action row -> pd_ee_delta_pose's normalised action (see the module docstring)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        delta_pos_m, delta_rotvec_rad = row_deltas(a)
        out = np.empty(7)
        out[:3] = delta_pos_m / MS_POS_SCALE_M
        # measured: pd_ee_delta_pose (root_aligned_body_rotation) turns the TCP by the inverse of
        # its Euler delta's matrix in the base frame, so it is given the Euler angles of R(-rv)
        out[3:6] = rotvec_to_xyz_euler(-delta_rotvec_rad) / MS_ROT_SCALE_RAD
        out[6] = -a[6]
        return np.clip(out, -1.0, 1.0)

    def step_baseline(self, action: np.ndarray) -> np.ndarray:
        """One env step with pd_ee_delta_pose; returns the (50, 6) wrenches, one per physics tick."""
        self._set_torque_mode(False)
        torch = self._torch
        u = self.u
        self._gripper_cmd = float(np.clip(action[6], -1.0, 1.0))
        u.agent.set_action(torch.tensor(self.ms_action(action)[None], dtype=torch.float32))
        arm = u.agent.controller.controllers["arm"]
        if bool(torch.equal(arm._target_qpos, arm._start_qpos)) and np.any(action[:6]):
            self.ik_failures += 1  # pd_ee_delta_pose's IK found no solution: the arm holds still
        n = self.task.ticks_per_step
        out = np.empty((n, 6))
        for i in range(n):
            out[i] = self._wrench
            u.agent.before_simulation_step()
            self._physics_step()
        self.step_count += 1
        return out

    # --- observation ----------------------------------------------------------------------------

    def observe(self, images: bool = False) -> Observation:
        s = self.robot_state()
        fingers = np.asarray(self._art.get_qpos(), dtype=np.float64)[7:9]
        return Observation.from_robot_state(
            s,
            step=self.step_count,
            time_s=self._time_s,
            instruction=self.task.instruction,
            gripper_opening_m=float(fingers.sum()),
            state=np.concatenate([s.tcp_pos_base_m, mat_to_rotvec(s.tcp_rot_base), fingers]),
            images=self.render() if images else {},
            privileged=self.privileged(),
        )

    def render(self) -> dict[str, np.ndarray]:
        """``wrist`` (hand_camera) and ``overview`` (base_camera) RGB uint8; {} unless render=True."""
        if not self._render_enabled:
            return {}
        obs = self.u.get_obs()
        sd = obs["sensor_data"]
        return {
            "wrist": sd["hand_camera"]["rgb"][0].cpu().numpy().astype(np.uint8),
            "overview": sd["base_camera"]["rgb"][0].cpu().numpy().astype(np.uint8),
        }

    def close(self) -> None:
        self._gym_env.close()
