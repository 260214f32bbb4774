"""The simulated cameras of ``compliantvla robot-sim``: rendered there, served through shared memory.

Why robot-sim renders (and not a MuJoCo copy of the scene in the client): the simulator owns the
scene's true state (the arm as simulated, the box, the board), and the client's side of the path
stays what it is on the robot: a camera thread that takes finished frames with their capture time
(``cameras.SimCamera``, beside ``RealSenseCamera`` and ``OpenCVCamera``). Rendering is a camera's
work, not the robot client's: in the client it would load the process that runs the 1 kHz loop
(35 ms of CPU per 224 px frame with EGL on our 2-core box, measured), which no real camera does.

robot-sim's side (``SimCameraServer``, a thread of the simulator's process): the cameras sit where
our MuJoCo scenes put theirs (``wrist`` on the hand looking along the fingers, ``overview`` over the
table, ``envs/mujoco/robot.py`` and ``scene.py``). It renders only the cameras a client asked for in
the last second, at the rate it asked for: per frame it asks the physics thread for the scene's
state (the post-step callback copies ``qpos`` and the mocap poses, and stamps the capture time),
computes the kinematics on its own ``MjData`` and renders; the physics never waits for it.

Transport: one POSIX shared-memory block named after the robot address (``cvla_cam_127_0_0_1``),
a float64 header and one image slot per camera, each under a sequence lock (odd while written).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from compliantvla.robots import hil

SIM_CAMERAS = ("wrist", "overview")
SIZE_PX = 224  # cameras.IMAGE_SIZE_PX
SERVER_GONE_S = 2.0  # the renderer's heartbeat older than this: robot-sim is gone or stalled
REQUEST_TTL_S = 1.0  # a camera is rendered while a client asked for it within this time

# header (float64 indices)
_FAILED, _SERVER_BEAT = 0, 1
_CAM0, _CAM_STRIDE = 8, 8  # per camera: base + offset
_SEQ, _CAP_MONO, _SIM_TIME, _REQ_BEAT, _REQ_RATE = 0, 1, 2, 3, 4
_HEADER = _CAM0 + _CAM_STRIDE * len(SIM_CAMERAS)
_IMAGE_BYTES = SIZE_PX * SIZE_PX * 3

# where our MuJoCo scenes put their cameras (envs/mujoco/robot.py, envs/mujoco/scene.py)
WRIST_POS_IN_HAND = "0.07 0 0.02"
WRIST_XYAXES = "0 1 0 1 0 0"
WRIST_FOVY_DEG = 75
OVERVIEW_EYE_M = np.array([1.5, -0.7, 0.95])
OVERVIEW_TARGET_M = np.array([0.38, 0.0, 0.18])
OVERVIEW_FOVY_DEG = 55
OFFSAMPLES = 0  # multisampling of the offscreen render (franky-sim's model asks for 8)


def block_name(robot_ip: str) -> str:
    """The shared-memory name of the frames for the robot-sim at ``robot_ip``."""
    return hil.block_name("cvla_cam_", robot_ip)


class FrameBlock:
    """One end of the frame block. ``create=True`` on robot-sim's side (it owns the block)."""

    def __init__(self, robot_ip: str, create: bool = False) -> None:
        size = _HEADER * 8 + _IMAGE_BYTES * len(SIM_CAMERAS)
        self._shm = hil.open_block(block_name(robot_ip), size, create)
        self.owner = create
        self.header = np.ndarray((_HEADER,), dtype=np.float64, buffer=self._shm.buf)
        self.images = np.ndarray(
            (len(SIM_CAMERAS), SIZE_PX, SIZE_PX, 3), dtype=np.uint8, buffer=self._shm.buf, offset=_HEADER * 8
        )
        if create:
            self.header[:] = 0.0

    # --- client side ------------------------------------------------------------------------

    def request(self, cam: int, rate_hz: float) -> None:
        """Ask for camera ``cam`` at ``rate_hz`` (repeat at least every ``REQUEST_TTL_S``)."""
        base = _CAM0 + _CAM_STRIDE * cam
        self.header[base + _REQ_RATE] = rate_hz
        self.header[base + _REQ_BEAT] = time.monotonic()

    @property
    def failed(self) -> bool:
        """Whether robot-sim could not render (its output says why)."""
        return bool(self.header[_FAILED])

    def server_age_s(self) -> float:
        """Seconds since the renderer's last heartbeat."""
        return time.monotonic() - float(self.header[_SERVER_BEAT])

    def read(self, cam: int, after_seq: int) -> tuple[np.ndarray, int, float, float] | None:
        """A frame newer than ``after_seq``: (image copy, seq, capture monotonic [s], sim time [s]);
        None when there is none yet (or it is being written)."""
        base = _CAM0 + _CAM_STRIDE * cam
        h = self.header
        for _ in range(10):
            s0 = float(h[base + _SEQ])
            if s0 % 2.0 or s0 / 2 <= after_seq:
                return None
            image = self.images[cam].copy()
            capture_s, sim_s = float(h[base + _CAP_MONO]), float(h[base + _SIM_TIME])
            if float(h[base + _SEQ]) == s0:
                return image, int(s0 // 2), capture_s, sim_s
        return None

    # --- robot-sim side ---------------------------------------------------------------------

    def write(self, cam: int, image: np.ndarray, capture_s: float, sim_s: float) -> None:
        base = _CAM0 + _CAM_STRIDE * cam
        h = self.header
        h[base + _SEQ] += 1.0  # odd: readers retry
        self.images[cam] = image
        h[base + _CAP_MONO] = capture_s
        h[base + _SIM_TIME] = sim_s
        h[base + _SEQ] += 1.0

    def wanted(self, now_s: float) -> list[tuple[int, float]]:
        """(camera, rate [Hz]) a client asked for within ``REQUEST_TTL_S``."""
        out = []
        for cam in range(len(SIM_CAMERAS)):
            base = _CAM0 + _CAM_STRIDE * cam
            if now_s - float(self.header[base + _REQ_BEAT]) < REQUEST_TTL_S:
                out.append((cam, float(self.header[base + _REQ_RATE])))
        return out

    def close(self) -> None:
        """Detach (robot-sim's side also removes the block); a second call does nothing."""
        if not hasattr(self, "header"):
            return
        del self.header, self.images
        hil.close_block(self._shm, self.owner)


def add_cameras(sim: Any, prefix: str = "robot0_") -> None:
    """Add the ``wrist`` and ``overview`` cameras to franky-sim's MJCF (before it starts)."""
    import xml.etree.ElementTree as ET

    from compliantvla.envs.mujoco.scene import look_at_xyaxes

    hand = next(b for b in sim.worldbody.iter("body") if b.get("name") == prefix + "hand")
    ET.SubElement(
        hand, "camera", name="wrist", pos=WRIST_POS_IN_HAND, xyaxes=WRIST_XYAXES, fovy=str(WRIST_FOVY_DEG)
    )
    xy = look_at_xyaxes(OVERVIEW_EYE_M, OVERVIEW_TARGET_M)
    ET.SubElement(
        sim.worldbody,
        "camera",
        name="overview",
        pos=" ".join(f"{v:g}" for v in OVERVIEW_EYE_M),
        xyaxes=" ".join(f"{v:.6f}" for v in xy),
        fovy=str(OVERVIEW_FOVY_DEG),
    )


class SimCameraServer(threading.Thread):
    """robot-sim's renderer thread (see the module docstring). ``after_step`` is franky-sim's
    post-step callback (physics thread): it copies the scene's state when the renderer asked."""

    def __init__(self, hostname: str) -> None:
        super().__init__(name="robot-sim-cameras", daemon=True)
        self.block = FrameBlock(hostname, create=True)
        self.model: Any = None
        self.data: Any = None
        self._want = False
        self._taken = threading.Event()
        self._stop_event = threading.Event()

    def bind(self, model: Any, data: Any) -> None:
        """The simulator's compiled model and data (after it started); then ``start()``."""
        self.model, self.data = model, data
        self._qpos = np.zeros(model.nq)
        self._mocap_pos = np.zeros((model.nmocap, 3))
        self._mocap_quat = np.zeros((model.nmocap, 4))
        self._capture = np.zeros(2)  # monotonic, sim time
        self.block.header[_SERVER_BEAT] = time.monotonic()

    def after_step(self, sim: Any) -> None:
        """Physics thread, every step: take the state for the renderer if it asked (a few copies)."""
        if self._want:
            self._take()
            self._want = False
            self._taken.set()

    def _take(self) -> None:
        """Copy the scene's state and stamp its capture time."""
        d = self.data
        np.copyto(self._qpos, d.qpos)
        np.copyto(self._mocap_pos, d.mocap_pos)
        np.copyto(self._mocap_quat, d.mocap_quat)
        self._capture[:] = (time.monotonic(), d.time)

    def run(self) -> None:
        import mujoco

        block, m = self.block, self.model
        renderer = options = None
        d = mujoco.MjData(m)
        try:
            next_s = time.monotonic()
            while not self._stop_event.is_set():
                now = time.monotonic()
                block.header[_SERVER_BEAT] = now
                wanted = block.wanted(now)
                if not wanted:
                    self._stop_event.wait(0.05)
                    next_s = time.monotonic()
                    continue
                if renderer is None:  # the GL context belongs to this thread
                    # franky-sim asks for 8x multisampling and 4096 px shadows; on a CPU renderer
                    # (EGL on llvmpipe) that costs several times the picture itself
                    m.vis.quality.offsamples = OFFSAMPLES
                    renderer = mujoco.Renderer(m, SIZE_PX, SIZE_PX)
                    options = mujoco.MjvOption()
                self._taken.clear()
                self._want = True
                if not self._taken.wait(0.02):  # the physics is paused: its state is still
                    self._want = False
                    self._take()
                d.qpos[:] = self._qpos
                d.mocap_pos[:] = self._mocap_pos
                d.mocap_quat[:] = self._mocap_quat
                mujoco.mj_kinematics(m, d)
                mujoco.mj_camlight(m, d)
                capture = self._capture.copy()
                images = []
                for cam, _ in wanted:
                    renderer.update_scene(d, camera=SIM_CAMERAS[cam], scene_option=options)
                    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0  # as envs/mujoco/scene.py
                    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                    images.append(renderer.render())
                for (cam, _), image in zip(wanted, images, strict=True):  # the pair goes out together
                    block.write(cam, image, capture[0], capture[1])
                rate_hz = max(rate for _, rate in wanted)
                next_s += 1.0 / rate_hz
                wait_s = next_s - time.monotonic()
                if wait_s > 0:
                    self._stop_event.wait(wait_s)
                else:
                    next_s = time.monotonic()  # behind (rendering is slower than asked): no burst
        except Exception as err:  # no GL, a render failure: the clients get a one-line error
            block.header[_FAILED] = 1.0
            why = " ".join(str(err).split())
            print(f"robot-sim: cameras failed: {type(err).__name__}: {why}", flush=True)
        finally:
            if renderer is not None:
                renderer.close()

    def stop(self) -> None:
        """End the thread and remove the block."""
        self._stop_event.set()
        if self.is_alive():
            self.join(2.0)
        self.block.close()
