"""Shared base of our own MuJoCo Franka scenes: robot on a table, cameras, the tick interface.

A task is one subclass (``r1_push.py``, ``r2_wipe.py``) that says only what differs: the objects it
adds to the spec, how a seed randomises them, success and failure, and a per-tick hook.

Tick order (1 kHz): ``robot_state()`` reads kinematics computed by ``mj_step1`` for the current
state; ``apply()`` writes torques; ``tick()`` runs ``mj_step2`` (integrates) and then ``mj_step1``
for the next state. The wrist F/T sensor is an acceleration-stage sensor, so the wrench read at a
tick is the one from the previous physics step (a 1 ms sensor delay, as on real hardware).

MuJoCo computes Coriolis and gravity together (``qfrc_bias``); the scene passes the sum as the term
the controller adds after its rate limiter (``RobotState.gravity_nm``) and ``coriolis_nm`` = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from compliantvla import kernels
from compliantvla.controller import Gains, ImpedanceController
from compliantvla.envs.mujoco.robot import (
    ARM_JOINTS,
    GRIPPER_OPEN_CTRL,
    HOME_Q_RAD,
    franka_spec,
)
from compliantvla.envs.proximity import MujocoProximity, subtree_body_ids
from compliantvla.formats import Observation, RobotState, TaskSpec, row_to_target
from compliantvla.rotations import cross3, mat_to_rotvec

TABLE_TOP_Z_M = 0.0
IMAGE_SIZE_PX = 224
# The effective mass the coach's N/m are meant for on this arm (TaskSpec.reference_mass_kg; out of
# contact K is scaled by M_eff / 7 kg, 1x-5x): the menagerie Panda's Lambda is 5-9 kg along x/y in
# the workspace and 25-29 kg along z near the table, where the arm folds. At 7 kg the top of R1's
# range keeps the baseline's bandwidth (its 2000 N/m on a ~7 kg axis), and a descent along z keeps up
# with its rows (R1's descent covered 0.5-0.7 mm of each 8 mm row without: docs/RESULTS.md).
REFERENCE_MASS_KG = 7.0


def look_at_xyaxes(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> list[float]:
    """MuJoCo camera ``xyaxes`` for a camera at ``eye`` looking at ``target``."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return [*x.tolist(), *y.tolist()]


@dataclass(frozen=True)
class BaselineGains:
    """The stiff fixed Cartesian impedance our scenes' "benchmark controller" runs.

    serl's Franka defaults (2000 N/m, 150 Nm/rad, damping 89 N s/m and 7 Nm s/rad): the
    position-style tracking a VLA's deltas are executed with, stiff enough to follow a 5 cm step
    within one 50 ms env step.
    """

    stiffness_n_per_m: float = 2000.0
    damping_ns_per_m: float = 89.0
    rot_stiffness_nm_per_rad: float = 150.0
    rot_damping_nms_per_rad: float = 7.0

    def gains(self) -> Gains:
        return Gains(
            stiffness_n_per_m=np.full(3, self.stiffness_n_per_m),
            damping_ns_per_m=np.full(3, self.damping_ns_per_m),
            rot_stiffness_nm_per_rad=np.full(3, self.rot_stiffness_nm_per_rad),
            rot_damping_nms_per_rad=np.full(3, self.rot_damping_nms_per_rad),
        )


# what the compiled loop (run_adaptor_ticks) stands in for, per tick; after_tick it calls between blocks
_PER_TICK_CALLS = ("robot_state", "apply", "tick", "after_tick")


class FrankaScene:
    """Base env: Franka on a table at 1 kHz, 20 Hz control. Subclasses add objects and rules."""

    task: TaskSpec
    settle_ticks: int = 200

    def __init__(self, render: bool = True) -> None:
        spec = franka_spec()
        self._add_world(spec)
        self.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        if not (np.all(self._arm_dof == np.arange(7)) and np.all(self._arm_qpos == np.arange(7))):
            raise RuntimeError("expected the arm joints to be the model's first seven dofs")
        self._finger_qpos = np.array(
            [m.jnt_qposadr[m.joint(j).id] for j in ("finger_joint1", "finger_joint2")]
        )
        self._tcp = m.site("tcp").id
        self._ft = m.site("ft_sensor").id
        self._hand = m.body("hand").id
        self._force_adr = m.sensor_adr[m.sensor("wrist_force").id]
        self._torque_adr = m.sensor_adr[m.sensor("wrist_torque").id]
        # Mass of everything the F/T sensor carries (hand + fingers), for gravity compensation.
        self._payload_mass_kg = float(m.body_subtreemass[self._hand])
        self._gravity = np.array(m.opt.gravity)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._mfull = np.zeros((m.nv, m.nv))
        self._state = RobotState.zeros(7)
        # the compiled state read (kernels.scene_state): the MjData arrays it reads, held once (they
        # view MjData's buffers, which live as long as self.data), and what it indexes them with
        self._compiled_state = kernels.use_compiled()
        if self._compiled_state:
            kernels.warm_up()
        d = self.data
        self._ctrl = d.ctrl
        self._state_arrays = (
            d.qpos,
            d.qvel,
            d.qfrc_bias,
            d.site_xpos,
            d.site_xmat,
            d.sensordata,
            d.subtree_com,
        )
        self._state_ids = np.array(
            [self._tcp, self._ft, self._hand, self._force_adr, self._torque_adr, *self._finger_qpos],
            dtype=np.int64,
        )
        self._weight_n = self._payload_mass_kg * self._gravity
        # the adaptor stage's ticks in one compiled call (run_adaptor_ticks), where numba and
        # libmujoco's entry points are there: the functions', then MjModel's, MjData's and the
        # scratch arrays' addresses (fixed for the scene's life)
        self._fused_addr: np.ndarray | None = None
        entry = kernels.mujoco_entry_points() if self._compiled_state else None
        if entry is not None:
            scratch = (a.ctypes.data for a in (self._jacp, self._jacr, self._mfull))
            self._fused_addr = np.array([*entry, m._address, d._address, *scratch], dtype=np.int64)
        self._fused_out = np.zeros(3)
        self._fuse_switch = True  # ``fuse_ticks``' setter (off: the per-tick loop, e.g. in tests)
        self._render_enabled = render
        self._renderer: mujoco.Renderer | None = None
        self._scene_option = mujoco.MjvOption()
        self.baseline_gains = BaselineGains()
        self._baseline = ImpedanceController()
        self._gripper_cmd = -1.0
        self.step_count = 0
        self.rng = np.random.default_rng(0)
        # the wrist proximity sensor the approach limiter reads (envs/proximity.py)
        self.proximity = MujocoProximity(
            m,
            self.data,
            self._tcp,
            robot_body_ids=subtree_body_ids(m, m.body("base").id),
            left_finger_body_ids={m.body("left_finger").id},
            right_finger_body_ids={m.body("right_finger").id},
        )

    # --- scene construction ------------------------------------------------------------------

    def _add_world(self, spec: mujoco.MjSpec) -> None:
        wb = spec.worldbody
        spec.add_material(name="table_mat", rgba=[0.55, 0.42, 0.3, 1])
        spec.add_material(name="floor_mat", rgba=[0.3, 0.3, 0.32, 1])
        wb.add_light(
            name="key", pos=[0.6, -0.6, 1.8], dir=[0, 0.3, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False
        )
        wb.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[3, 3, 0.1],
            pos=[0, 0, -0.75],
            material="floor_mat",
        )
        wb.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.45, 0.6, 0.02],
            pos=[0.62, 0, TABLE_TOP_Z_M - 0.02],
            friction=[0.4, 0.005, 0.0001],
            material="table_mat",
        )
        eye = np.array([1.5, -0.7, 0.95])
        target = np.array([0.38, 0.0, 0.18])
        wb.add_camera(name="overview", pos=eye.tolist(), xyaxes=look_at_xyaxes(eye, target), fovy=55)

    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies to ``spec`` (called once, before compiling)."""

    # --- task hooks --------------------------------------------------------------------------

    def reset_task(self, rng: np.random.Generator) -> None:
        """Place the task's objects for this seed (qpos only; no recompile)."""

    def after_tick(self) -> None:
        """Per physics tick bookkeeping (e.g. which whiteboard patches are cleaned)."""

    def success(self) -> bool:
        return False

    def failure(self) -> str | None:
        return None

    def privileged(self) -> dict:
        """Simulator state for stand-in policies."""
        return {}

    def task_metrics(self) -> dict:
        """Per-episode extras for the results (the task's subclass says which; none here)."""
        return {}

    def home_q(self, rng: np.random.Generator) -> np.ndarray:
        return HOME_Q_RAD + rng.normal(0.0, 0.02, 7)

    # --- episode -----------------------------------------------------------------------------

    def reset(self, seed: int) -> Observation:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.rng = np.random.default_rng(seed)
        d.qpos[self._arm_qpos] = self.home_q(self.rng)
        d.qpos[self._finger_qpos] = 0.04
        d.ctrl[7] = GRIPPER_OPEN_CTRL
        self._gripper_cmd = -1.0
        self.reset_task(self.rng)
        mujoco.mj_forward(m, d)
        mujoco.mj_step1(m, d)
        # Let objects come to rest while the arm holds its pose with the baseline gains.
        state = self.robot_state()
        self._baseline.reset(state)
        hold_pos, hold_rot = state.tcp_pos_base_m.copy(), state.tcp_rot_base.copy()
        gains = self.baseline_gains.gains()
        for _ in range(self.settle_ticks):
            s = self.robot_state()
            self._baseline.prepare(s)
            tau = self._baseline.compute(s, hold_pos, hold_rot, gains)
            self.apply(tau, -1.0)
            self.tick()
        d.time = 0.0
        self.step_count = 0
        self.on_episode_start()
        return self.observe()

    def on_episode_start(self) -> None:
        """Called after settling, before the first env step."""

    # --- tick interface (adaptor path) ---------------------------------------------------------

    def robot_state(self) -> RobotState:
        """The arm's state now (the one ``RobotState`` this env owns, refilled in place)."""
        if self._compiled_state:
            return self._robot_state_compiled()
        return self.robot_state_reference()

    def _robot_state_compiled(self) -> RobotState:
        m, d, s = self.model, self.data, self._state
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._tcp)
        mujoco.mj_fullM(m, d, self._mfull)
        s.gripper_opening_m = kernels.scene_state(
            *self._state_arrays,
            self._jacp,
            self._jacr,
            self._mfull,
            self._state_ids,
            self._weight_n,
            s.q_rad,
            s.dq_rad_per_s,
            s.tcp_pos_base_m,
            s.tcp_rot_base,
            s.jac_base,
            s.mass_matrix,
            s.coriolis_nm,
            s.gravity_nm,
            s.wrench_base_n,
        )
        s.time_s = float(d.time)
        return s

    def robot_state_reference(self) -> RobotState:
        """``robot_state`` in readable numpy: the definition ``kernels.scene_state`` is held to."""
        m, d, s = self.model, self.data, self._state
        s.q_rad[:] = d.qpos[:7]
        s.dq_rad_per_s[:] = d.qvel[:7]
        s.tcp_pos_base_m[:] = d.site_xpos[self._tcp]
        s.tcp_rot_base[:] = d.site_xmat[self._tcp].reshape(3, 3)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._tcp)
        s.jac_base[:3] = self._jacp[:, :7]
        s.jac_base[3:] = self._jacr[:, :7]
        mujoco.mj_fullM(m, d, self._mfull)
        s.mass_matrix[:] = self._mfull[:7, :7]
        s.gravity_nm[:] = d.qfrc_bias[:7]
        s.coriolis_nm[:] = 0.0
        self._read_wrench(s.wrench_base_n)
        s.gripper_opening_m = float(d.qpos[self._finger_qpos].sum())
        s.time_s = float(d.time)
        return s

    def _read_wrench(self, out: np.ndarray) -> None:
        """External wrench on the hand, base frame, at the flange; the hand's weight removed.

        MuJoCo's force/torque sensors report what the parent (link 7) exerts on the hand subtree,
        in the sensor frame. At rest in free space that balances the payload weight; with contact
        the difference is minus the environment's wrench on the hand.
        """
        d = self.data
        rot = d.site_xmat[self._ft].reshape(3, 3)
        f_parent = rot @ d.sensordata[self._force_adr : self._force_adr + 3]
        t_parent = rot @ d.sensordata[self._torque_adr : self._torque_adr + 3]
        weight = self._payload_mass_kg * self._gravity  # (0, 0, -m g)
        com_offset = d.subtree_com[self._hand] - d.site_xpos[self._ft]
        out[:3] = -(f_parent + weight)
        out[3:] = -(t_parent + cross3(com_offset, weight))

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None:
        ctrl = self._ctrl
        ctrl[:7] = torque_nm
        ctrl[7] = self._set_gripper(gripper)

    def _set_gripper(self, gripper: float) -> float:
        """Keep the gripper command, clipped to [-1, 1]; returns the hand actuator's ctrl."""
        # np.clip's value for a scalar (NaN stays NaN) at a tenth of its cost: this runs every tick
        self._gripper_cmd = min(max(float(gripper), -1.0), 1.0)
        # Hand actuator: 255 = open .. 0 = closed; action -1 open .. +1 closed.
        return GRIPPER_OPEN_CTRL * 0.5 * (1.0 - self._gripper_cmd)

    def tick(self) -> None:
        mujoco.mj_step2(self.model, self.data)
        mujoco.mj_step1(self.model, self.data)
        self.after_tick()

    # --- the adaptor stage's ticks in one compiled call ------------------------------------------

    def fused_block_ticks(self, remaining: int) -> int:
        """How many of the ``remaining`` ticks one compiled call may run before ``after_tick`` must
        see the state: all here (this scene's ``after_tick`` does nothing). A task whose
        ``after_tick`` looks at the state every k ticks ends each block on such a tick."""
        return remaining

    def after_ticks(self, n: int) -> None:
        """``n`` calls of ``after_tick`` after a block of compiled ticks that ended where
        ``fused_block_ticks`` said (a task may count them in one go)."""
        for _ in range(n):
            self.after_tick()

    @property
    def fuse_ticks(self) -> bool:
        """Whether ``run_adaptor_ticks`` runs compiled: numba and libmujoco's entry points are there,
        the switch is on, and the per-tick calls it stands in for are this class's own (not
        overridden by a subclass, not replaced on the instance, as a test's logged tick is)."""
        cls, own = type(self), self.__dict__
        return (
            self._fuse_switch
            and self._fused_addr is not None
            and all(getattr(cls, f) is getattr(FrankaScene, f) for f in _PER_TICK_CALLS[:3])
            and not any(f in own for f in _PER_TICK_CALLS)
        )

    @fuse_ticks.setter
    def fuse_ticks(self, on: bool) -> None:
        self._fuse_switch = bool(on)

    def run_adaptor_ticks(self, adaptor, monitor, n: int) -> tuple[int, np.ndarray | None]:
        """Up to ``n`` ticks of the adaptor stage in compiled calls (``kernels.fused_ticks``): per
        tick the state read, ``monitor.update`` on its wrench, ``adaptor.tick``, ``apply`` with the
        adaptor's gripper and ``tick``, as the protocol's per-tick loop runs them, without a Python
        call per step of it. Returns (ticks done, the last tick's torque buffer).

        (0, None) where ``fuse_ticks`` is off or the adaptor is not ``fusable``: the caller's loop
        then makes every per-tick call itself; fewer than ``n`` after a tick the adaptor's kernel
        declined (that tick ran its reference tick here): the caller's per-tick
        loop does the rest.
        """
        if not (self.fuse_ticks and adaptor.fusable()):
            return 0, None
        m, d, s, out = self.model, self.data, self._state, self._fused_out
        gripper = adaptor.gripper
        gripper_ctrl = self._set_gripper(gripper)  # apply's, once per call
        mon = monitor.to_array()
        adaptor.enter_compiled()
        after = (
            *self._state_arrays, self._ctrl, self._jacp, self._jacr, self._mfull, self._state_ids,
            self._weight_n, s.q_rad, s.dq_rad_per_s, s.tcp_pos_base_m, s.tcp_rot_base, s.jac_base,
            s.mass_matrix, s.coriolis_nm, s.gravity_nm, s.wrench_base_n, mon, *adaptor.compiled_args(), out,
        )  # fmt: skip
        addr, period_s, fused_ticks = self._fused_addr, m.opt.timestep, kernels.fused_ticks
        done = ran = want = 0
        while done < n:
            want = self.fused_block_ticks(n - done)
            ran = fused_ticks(addr, want, d.time, period_s, gripper_ctrl, *after)
            self.after_ticks(ran)
            done += ran
            if ran < want:
                break
        monitor.load_array(mon)
        s.time_s, s.gripper_opening_m = float(out[0]), float(out[1])
        tau = None
        if done:
            adaptor.leave_compiled()
            tau = adaptor.compiled_torque_nm
        if ran < want:  # declined: its state is read and judged; the adaptor's reference tick runs it
            tau = adaptor.tick(s)
            self.apply(tau, gripper)
            self.tick()
            done += 1
        return done, tau

    @property
    def ticks_per_step(self) -> int:
        return self.task.ticks_per_step

    # --- env-step interface --------------------------------------------------------------------

    def action_target(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The Cartesian target of one action row, relative to the current TCP pose (OSC convention)."""
        s = self.robot_state()
        return row_to_target(s.tcp_pos_base_m, s.tcp_rot_base, action)

    def step_baseline(self, action: np.ndarray) -> np.ndarray:
        """One env step tracked by the stiff fixed impedance; returns (ticks, 6) wrenches."""
        if self.step_count == 0:
            self._baseline.reset(self.robot_state())
        pos, rot = self.action_target(action)
        gains = self.baseline_gains.gains()
        out = np.empty((self.ticks_per_step, 6))
        for i in range(self.ticks_per_step):
            s = self.robot_state()
            out[i] = s.wrench_base_n
            self._baseline.prepare(s)
            self.apply(self._baseline.compute(s, pos, rot, gains), float(action[6]))
            self.tick()
        self.step_count += 1
        return out

    def end_step(self) -> None:
        """Bookkeeping after an env step driven through the tick interface."""
        self.step_count += 1

    def proximity_m(self, direction_base: np.ndarray) -> float | np.ndarray:
        """The gap [m] from the hand to the next surface along ``direction_base`` (3,), or along
        each row of a (k, 3) batch (inf: none); the base frame is the world frame here."""
        d = np.asarray(direction_base, dtype=np.float64)
        return self.proximity.gap_m(d) if d.ndim == 1 else self.proximity.gaps_m(d)

    def observe(self, images: bool = False) -> Observation:
        s = self.robot_state()
        rotvec = mat_to_rotvec(s.tcp_rot_base)
        fingers = self.data.qpos[self._finger_qpos].copy()
        return Observation.from_robot_state(
            s,
            step=self.step_count,
            time_s=float(self.data.time),
            instruction=self.task.instruction,
            gripper_opening_m=float(fingers.sum()),
            state=np.concatenate([s.tcp_pos_base_m, rotvec, fingers]),
            images=self.render() if images else {},
            privileged=self.privileged(),
        )

    # --- rendering -----------------------------------------------------------------------------

    def render(self) -> dict[str, np.ndarray]:
        """Wrist and overview RGB images, 224x224 uint8 (headless: set MUJOCO_GL=egl or osmesa)."""
        if not self._render_enabled:
            return {}
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, IMAGE_SIZE_PX, IMAGE_SIZE_PX)
        r = self._renderer
        out = {}
        for cam in ("wrist", "overview"):
            r.update_scene(self.data, camera=cam, scene_option=self._scene_option)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            out[cam] = r.render().copy()
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
