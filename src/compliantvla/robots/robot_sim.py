"""``compliantvla robot-sim``: a Franka protocol simulator with a task's scene, on loopback.

Built on franky-sim's MuJoCo server (``franky_sim.MujocoSimulator`` + ``SimulationServer``),
which speaks libfranka's network protocol, so ``pylibfranka.Robot("127.0.0.1")`` drives it
exactly as it drives a robot: torque control at 1 kHz, gravity compensated by the "robot"
(franky-sim adds its own gravity model to every commanded torque, as the Franka firmware does).
Its stock ``franky-sim`` command has a robot and no scene; this one adds the task's objects
(R1: the 3 kg box and the target; R2: the whiteboard and the eraser in the hand), and publishes
what franky-sim does not report (its ``O_F_ext_hat_K`` is always zero): the wrist wrench from
the scene's contacts and the task's judge, through the shared-memory side channel of
``robots/hil.py``; and it renders the ``wrist`` and ``overview`` cameras a client asks for
(``robots/sim_cameras.py``, read by ``cameras.SimCamera``).

This module imports franky_sim and must run in its own process: a pylibfranka client in the
simulator's process hangs in its constructor (checked for issue 14), and ``import franky`` and
``import pylibfranka`` are reported not to share one.

The scenes mirror ``envs/mujoco/r1_push.py`` (box, friction, target, tip rule, seed draws) and
``envs/mujoco/r2_wipe.py`` (board, mark grid, eraser pad, cleaning rule, seed draws);
franky-sim's FR3 comes from the same MJCF our MuJoCo scenes use, on a ground plane at z = 0
where our scenes have a table top at z = 0.
"""

from __future__ import annotations

import signal
import sys
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from compliantvla.robots import hil, sim_cameras

# R2's geometry: envs/mujoco/r2_wipe.py (imported lazily there: that module builds MjSpec scenes)
BOARD_HALF_M = np.array([0.2, 0.15, 0.005])
MARK_CELLS = (12, 4)
PATCH_M = 0.01
ERASER_HALF_M = np.array([0.03, 0.02, 0.01])
ERASER_Z_IN_HAND_M = 0.1034 + ERASER_HALF_M[2] * 0.2
CLEAN_FORCE_N = 0.5
HOME_Q_RAD = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.7853981634])
PREFIX = "robot0_"  # franky-sim's names for its first robot
HAND_BODIES = ("hand", "left_finger", "right_finger")

SIM_TASKS = ("R1", "R2")

# R1's geometry: envs/mujoco/r1_push.py
BOX_HALF_M = np.array([0.06, 0.06, 0.05])
BOX_MASS_KG = 3.0
SUCCESS_RADIUS_M = 0.02
TIP_ANGLE_DEG = 25.0


class _HilScene:
    """What the task scenes share: the hand's contact wrench and the reset/start handshake."""

    task_id = ""

    def __init__(self, channel: hil.HilChannel) -> None:
        self.ch = channel
        self.model: Any = None
        self.data: Any = None
        self._f6 = np.zeros(6)
        self._tick = 0
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._pair: set[int] = set()  # a geom pair whose normal force is the task's (R2: eraser-board)
        self._pair_force_n = 0.0

    def draws(self, seed: int) -> tuple[np.ndarray, ...]:  # pragma: no cover - per task
        raise NotImplementedError

    def build(self, sim: Any) -> None:  # pragma: no cover - per task
        raise NotImplementedError

    def reset(self, seed: int) -> None:  # pragma: no cover - per task
        raise NotImplementedError

    def bind(self, model: Any, data: Any) -> None:
        """Index the compiled model: which geoms are the hand's, which the robot's."""
        import mujoco

        self.model, self.data = model, data
        self._mj = mujoco
        hand_ids = {model.body(PREFIX + b).id for b in HAND_BODIES}
        self._hand_body = model.body(PREFIX + "hand").id
        self._hand_geom = np.array([model.geom_bodyid[g] in hand_ids for g in range(model.ngeom)])
        robot_root = model.body(PREFIX + "fr3_link0").id
        self._robot_geom = np.array(
            [self._in_subtree(model, model.geom_bodyid[g], robot_root) for g in range(model.ngeom)]
        )
        self.ch.buf[hil.TASK] = hil.TASK_CODES[self.task_id]

    def start(self, model: Any, data: Any, seed: int) -> None:
        """Bind to the compiled model (after the server started it) and lay out episode ``seed``."""
        self.bind(model, data)
        self.reset(seed)

    @staticmethod
    def _in_subtree(model: Any, body: int, root: int) -> bool:
        while body > 0:
            if body == root:
                return True
            body = model.body_parentid[body]
        return False

    def _contacts(self) -> None:
        """Sum the contact wrench the scene applies on the hand subtree (base frame, torque about
        the flange), and the normal force of the task's geom pair."""
        m, d, f6 = self.model, self.data, self._f6
        force = np.zeros(3)
        torque = np.zeros(3)
        flange = d.xpos[self._hand_body]
        pair_n = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom1, c.geom2
            on1, on2 = self._hand_geom[g1], self._hand_geom[g2]
            if on1 == on2 or self._robot_geom[g2 if on1 else g1]:
                continue  # not between the hand and the scene
            self._mj.mj_contactForce(m, d, i, f6)
            frame = c.frame.reshape(3, 3)
            # MuJoCo's contact frame: the normal points from geom1 to geom2 and the (repulsive)
            # force acts on geom2 along it, so the hand's share has the sign of its side
            f_world = frame.T @ f6[:3]
            if on1:
                f_world = -f_world
            force += f_world
            torque += np.cross(c.pos - flange, f_world)
            if {g1, g2} == self._pair:
                pair_n += abs(f6[0])
        self._pair_force_n = pair_n
        self._force, self._torque = force, torque

    def _handshake(self) -> bool:
        """Carry out a reset or start request of the client; True on a start (episode begins)."""
        ch = self.ch
        req = int(ch.buf[hil.RESET_REQUEST])
        if req != int(ch.buf[hil.RESET_ACK]):
            self.reset(int(ch.buf[hil.RESET_SEED]))
            ch.buf[hil.RESET_ACK] = float(req)
        start = int(ch.buf[hil.START_REQUEST])
        if start != int(ch.buf[hil.START_ACK]):
            ch.buf[hil.START_ACK] = float(start)
            return True
        return False


class PushBoxHil(_HilScene):
    """R1 on franky-sim's MuJoCo model: the 3 kg box and the target; box pose, error and tilt."""

    task_id = "R1"

    def __init__(self, channel: hil.HilChannel) -> None:
        super().__init__(channel)
        self._target_xy = np.array([0.62, 0.0])

    @staticmethod
    def draws(seed: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(home q [rad], box xy [m], box yaw [rad], target xy [m]) for ``seed``: the draws of
        ``FrankaScene.reset`` + ``PushBox.reset_task`` in that order."""
        rng = np.random.default_rng(seed)
        home = HOME_Q_RAD + rng.normal(0.0, 0.02, 7)
        box_xy = np.array([0.42 + rng.uniform(-0.03, 0.03), rng.uniform(-0.08, 0.08)])
        yaw = float(rng.uniform(-0.1, 0.1))
        dist = rng.uniform(0.15, 0.2)
        ang = yaw + rng.uniform(-0.1, 0.1)
        return home, box_xy, yaw, box_xy + dist * np.array([np.cos(ang), np.sin(ang)])

    def build(self, sim: Any) -> None:
        box = ET.SubElement(sim.worldbody, "body", name="box", pos=f"0.45 0 {BOX_HALF_M[2]}")
        ET.SubElement(box, "freejoint", name="box_free")
        ET.SubElement(
            box,
            "geom",
            name="box_geom",
            type="box",
            size=" ".join(f"{v:g}" for v in BOX_HALF_M),
            mass=f"{BOX_MASS_KG:g}",
            friction="0.35 0.005 0.0001",
            rgba="0.2 0.35 0.75 1",
        )
        tgt = ET.SubElement(sim.worldbody, "body", name="target", pos="0.62 0 0.0005", mocap="true")
        ET.SubElement(
            tgt,
            "geom",
            name="target_geom",
            type="cylinder",
            size=f"{SUCCESS_RADIUS_M * 2:g} 0.0005",
            contype="0",
            conaffinity="0",
            rgba="0.1 0.8 0.2 0.6",
        )

    def bind(self, model: Any, data: Any) -> None:
        super().bind(model, data)
        jnt = model.joint("box_free")
        self._box_qpos = int(model.jnt_qposadr[jnt.id])
        self._box_dof = int(model.jnt_dofadr[jnt.id])
        self._box_body = model.body("box").id
        self._target_mocap = model.body("target").mocapid[0]

    def reset(self, seed: int) -> None:
        home, box_xy, yaw, target_xy = self.draws(seed)
        d = self.data
        a, v = self._box_qpos, self._box_dof
        d.qpos[a : a + 3] = [box_xy[0], box_xy[1], BOX_HALF_M[2]]
        d.qpos[a + 3 : a + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        d.qvel[v : v + 6] = 0.0
        self._target_xy = target_xy
        d.mocap_pos[self._target_mocap] = [*target_xy, 0.0005]
        self._mj.mj_forward(self.model, d)
        ch = self.ch
        ch.begin_write()
        ch.buf[hil.HOME_Q] = home
        ch.buf[hil.TARGET_XY] = target_xy
        self._publish_box()
        ch.end_write()

    def _publish_box(self) -> None:
        d, ch = self.data, self.ch
        pos = d.xpos[self._box_body]
        rot = d.xmat[self._box_body]
        ch.buf[hil.BOX_POS] = pos
        ch.buf[hil.BOX_ROT] = rot
        ch.buf[hil.BOX_ERROR_M] = float(np.hypot(pos[0] - self._target_xy[0], pos[1] - self._target_xy[1]))
        ch.buf[hil.BOX_TILT_DEG] = float(np.degrees(np.arccos(np.clip(rot[8], -1.0, 1.0))))

    def after_step(self, sim: Any) -> None:
        """franky-sim's post-step callback (every 1 ms physics step)."""
        self._handshake()
        self._tick += 1
        self._contacts()
        ch = self.ch
        ch.begin_write()
        ch.buf[hil.TIME_S] = float(self.data.time)
        ch.buf[2:5] = self._force
        ch.buf[5:8] = self._torque
        self._publish_box()
        ch.end_write()


class WipeBoardHil(_HilScene):
    """R2 on franky-sim's MuJoCo model: scene objects, per-step wrench and cleaning, resets."""

    task_id = "R2"

    def __init__(self, channel: hil.HilChannel) -> None:
        super().__init__(channel)
        self._patch_xy = np.zeros((MARK_CELLS[0] * MARK_CELLS[1], 2))
        self._cleaned = np.zeros(len(self._patch_xy), dtype=bool)
        self._board_xy = np.array([0.5, 0.0])

    @staticmethod
    def draws(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(home q [rad], board xy [m], patch centres (48, 2) [m]) for ``seed``: the draws of
        ``FrankaScene.reset`` + ``WipeBoard.reset_task`` in that order, so seeds match the sim."""
        rng = np.random.default_rng(seed)
        home = HOME_Q_RAD + rng.normal(0.0, 0.02, 7)
        board_xy = np.array([0.5 + rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05)])
        nx, ny = MARK_CELLS
        centre = board_xy + rng.uniform([-0.05, -0.05], [0.05, 0.05])
        gx = (np.arange(nx) - (nx - 1) / 2) * PATCH_M
        gy = (np.arange(ny) - (ny - 1) / 2) * PATCH_M
        xy = np.array([(centre[0] + x, centre[1] + y) for x in gx for y in gy])
        return home, board_xy, xy

    def build(self, sim: Any) -> None:
        """Add the board and the eraser to franky-sim's MJCF (after ``add_robot``, before start)."""
        board = ET.SubElement(
            sim.worldbody, "body", name="board", pos=f"0.5 0 {BOARD_HALF_M[2]}", mocap="true"
        )
        ET.SubElement(
            board,
            "geom",
            name="board_geom",
            type="box",
            size=" ".join(f"{v:g}" for v in BOARD_HALF_M),
            friction="0.3 0.005 0.0001",
            rgba="0.95 0.95 0.97 1",
        )
        hand = next(b for b in sim.worldbody.iter("body") if b.get("name") == PREFIX + "hand")
        ET.SubElement(
            hand,
            "geom",
            name="eraser",
            type="box",
            size=" ".join(f"{v:g}" for v in ERASER_HALF_M),
            pos=f"0 0 {ERASER_Z_IN_HAND_M:g}",
            mass="0.05",
            friction="0.3 0.005 0.0001",
            rgba="0.15 0.15 0.15 1",
        )

    def bind(self, model: Any, data: Any) -> None:
        super().bind(model, data)
        self._eraser = model.geom("eraser").id
        self._board = model.geom("board_geom").id
        self._pair = {self._eraser, self._board}
        self._board_mocap = model.body("board").mocapid[0]

    def reset(self, seed: int) -> None:
        """Lay out the board and the mark of ``seed`` and publish them with the seed's home q."""
        home, board_xy, xy = self.draws(seed)
        self._board_xy = board_xy
        self.data.mocap_pos[self._board_mocap] = [*board_xy, BOARD_HALF_M[2]]
        self._patch_xy = xy
        self._cleaned[:] = False
        ch = self.ch
        ch.begin_write()
        ch.buf[hil.HOME_Q] = home
        ch.buf[hil.PATCH_XY] = xy.ravel()
        ch.buf[hil.CLEANED] = 0.0
        ch.buf[hil.CLEANED_FRACTION] = 0.0
        ch.buf[hil.BOARD_TOP_Z_M] = 2 * BOARD_HALF_M[2]
        ch.end_write()

    def _clean(self) -> bool:
        if self._pair_force_n < CLEAN_FORCE_N:
            return False
        d = self.data
        pos = d.geom_xpos[self._eraser]
        rot = d.geom_xmat[self._eraser].reshape(3, 3)
        local = (self._patch_xy - pos[:2]) @ rot[:2, :2]
        under = (np.abs(local[:, 0]) <= ERASER_HALF_M[0]) & (np.abs(local[:, 1]) <= ERASER_HALF_M[1])
        new = under & ~self._cleaned
        if new.any():
            self._cleaned |= new
            return True
        return False

    def after_step(self, sim: Any) -> None:
        """franky-sim's post-step callback (every 1 ms physics step)."""
        ch = self.ch
        restarted = self._handshake()
        if restarted:  # the mark is whole again when the episode starts (after the move there)
            self._cleaned[:] = False
        self._tick += 1
        self._contacts()
        cleaned = self._clean() if self._tick % 5 == 0 else False  # every 5 ms, as the scene does
        ch.begin_write()
        ch.buf[hil.TIME_S] = float(self.data.time)
        ch.buf[2:5] = self._force
        ch.buf[5:8] = self._torque
        ch.buf[hil.ERASER_NORMAL_FORCE_N] = self._pair_force_n
        if cleaned or restarted:
            ch.buf[hil.CLEANED] = self._cleaned
            ch.buf[hil.CLEANED_FRACTION] = float(self._cleaned.mean())
        ch.end_write()


def serve(task_id: str, hostname: str = "127.0.0.1", seed: int = 0, realtime: float = 1.0) -> int:
    """Run the simulator for ``task_id`` on ``hostname`` until SIGINT/SIGTERM; returns 0."""
    if task_id not in SIM_TASKS:
        raise ValueError(f"robot-sim has the scene of {', '.join(SIM_TASKS)}; got {task_id!r}")
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # the cameras render headless (before mujoco loads)
    import franky_sim
    from franky_sim.mujoco_simulator import MujocoSimulator

    def _stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    channel = hil.HilChannel(hostname, create=True)
    scene: _HilScene = PushBoxHil(channel) if task_id == "R1" else WipeBoardHil(channel)
    cameras = sim_cameras.SimCameraServer(hostname)  # renders only what a client asks for
    try:
        home = scene.draws(seed)[0]
        with MujocoSimulator(enable_visualization=False) as sim:
            sim.add_robot(initial_q=tuple(float(v) for v in home))
            scene.build(sim)
            sim_cameras.add_cameras(sim)
            sim.register_post_step_callback(scene.after_step)
            sim.register_post_step_callback(cameras.after_step)
            try:
                server = franky_sim.SimulationServer(sim, hostname_candidates=[hostname])
                server.init()
            except OSError as err:
                raise OSError(
                    err.errno, f"cannot serve the Franka protocol on {hostname}: {err.strerror or err}"
                ) from err
            try:
                scene.start(sim.model, sim.data, seed)
                cameras.bind(sim.model, sim.data)
                cameras.start()
                channel.buf[hil.READY] = 1.0
                print(
                    f"robot-sim: {task_id} (seed {seed}) serving the Franka protocol on {hostname}; "
                    "Ctrl+C stops it",
                    flush=True,
                )
                try:
                    server.run_forever(realtime)
                except KeyboardInterrupt:
                    print("robot-sim: stopped", flush=True)
            finally:
                cameras.stop()
                server.cleanup()
    finally:
        channel.close()
        cameras.block.close()
    return 0


if __name__ == "__main__":  # python -m compliantvla.robots.robot_sim [HOST]
    sys.exit(serve("R2", sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1"))
