"""The side channel between ``compliantvla robot-sim`` and the robot backend on the same machine.

franky-sim speaks the Franka network protocol but reports ``O_F_ext_hat_K`` as zero and knows
nothing of a task. So for hardware-in-the-loop runs the simulator side publishes, every 1 ms
physics step, what a real cell gets from its own sensors and its operator:

- the wrist wrench: an ideal simulated F/T sensor (the sum of the contact wrenches the scene
  applies on the hand, the fingers and the held tool, base frame, torque about the flange), the
  same role an external F/T sensor plays on a real arm (``robots.franka.WrenchSource``);
- the task's judge: R2's patch centres, which are cleaned, the board height; R1's box pose and
  target; so success is decided on the simulator side, as an operator decides it on the robot;
- the episode's start: the home joint configuration drawn for a seed (the same draws as the
  MuJoCo scenes ``envs/mujoco/r1_push.py`` and ``r2_wipe.py``).

Transport: one POSIX shared-memory block of float64 named after the robot address, so several
simulators on different loopback addresses do not collide. Two writers, each owning its own
fields: the simulator writes the state block under a sequence lock (odd while writing), the client
writes only the reset request. Readers copy into preallocated arrays and retry on a torn read,
so the 1 kHz tick never allocates or blocks on it.
"""

from __future__ import annotations

import contextlib
from multiprocessing import resource_tracker, shared_memory

import numpy as np

N_PATCHES = 48  # R2: MARK_CELLS 12 x 4

# layout (float64 indices)
SEQ = 0  # sequence lock: odd while the simulator writes
TIME_S = 1  # simulator time [s]
WRENCH = slice(2, 8)  # external wrench on the hand [N, Nm], base frame, torque about the flange
CLEANED_FRACTION = 8
BOARD_TOP_Z_M = 9
RESET_REQUEST = 10  # client: a counter, incremented for each reset
RESET_SEED = 11  # client: the seed of that reset
RESET_ACK = 12  # simulator: the last RESET_REQUEST it carried out
ERASER_NORMAL_FORCE_N = 13
READY = 14  # simulator: 1 once the server accepts connections
HOME_Q = slice(16, 23)  # the seed's home joint configuration [rad]
START_REQUEST = 24  # client: a counter, incremented when the episode starts (after homing)
START_ACK = 25  # simulator: the last START_REQUEST it carried out (the mark is whole again)
PATCH_XY = slice(32, 32 + 2 * N_PATCHES)  # patch centres (x, y) [m], row-major
CLEANED = slice(32 + 2 * N_PATCHES, 32 + 3 * N_PATCHES)  # 1.0 where cleaned
# R1 (push the heavy box)
BOX_POS = slice(176, 179)  # box centre [m], base frame
BOX_ROT = slice(179, 188)  # box orientation, row-major 3x3
TARGET_XY = slice(188, 190)  # target centre [m]
BOX_ERROR_M = 190  # box centre to target, in the table plane [m]
BOX_TILT_DEG = 191  # the box's up axis from vertical [deg]
TASK = 192  # simulator: 1 = R1, 2 = R2
SIZE = 200
TASK_CODES = {"R1": 1.0, "R2": 2.0}


def block_name(prefix: str, robot_ip: str) -> str:
    """A shared-memory name for the simulator at ``robot_ip`` (e.g. ``cvla_hil_127_0_0_1``)."""
    return prefix + "".join(c if c.isalnum() else "_" for c in robot_ip)


def channel_name(robot_ip: str) -> str:
    """The side channel's shared-memory name for the simulator at ``robot_ip``."""
    return block_name("cvla_hil_", robot_ip)


def open_block(name: str, size: int, create: bool) -> shared_memory.SharedMemory:
    """Create (the simulator's side, which owns the block) or attach to a shared-memory block.

    Creating first removes a block left behind by a simulator that was killed. Attaching raises
    FileNotFoundError when no simulator made it.
    """
    if create:
        try:
            stale = shared_memory.SharedMemory(name=name)
            stale.close()
            stale.unlink()
        except FileNotFoundError:
            pass
        return shared_memory.SharedMemory(name=name, create=True, size=size)
    shm = shared_memory.SharedMemory(name=name)
    # Python 3.11 registers an attached block with this process's resource tracker, which would
    # unlink the simulator's block when the client exits: the simulator owns it.
    resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    return shm


def close_block(shm: shared_memory.SharedMemory, owner: bool) -> None:
    """Detach; the owner also removes the block."""
    shm.close()
    if owner:
        with contextlib.suppress(FileNotFoundError):
            shm.unlink()


class HilChannel:
    """One end of the side channel. ``create=True`` on the simulator side (it owns the block)."""

    def __init__(self, robot_ip: str, create: bool = False) -> None:
        self._shm = open_block(channel_name(robot_ip), SIZE * 8, create)
        self.owner = create
        self.buf = np.ndarray((SIZE,), dtype=np.float64, buffer=self._shm.buf)
        if create:
            self.buf[:] = 0.0
        self._copy = np.zeros(SIZE)

    # --- simulator side -------------------------------------------------------------------------

    def begin_write(self) -> None:
        self.buf[SEQ] += 1.0  # odd: a reader seeing this retries

    def end_write(self) -> None:
        self.buf[SEQ] += 1.0

    # --- client side ----------------------------------------------------------------------------

    def snapshot(self, tries: int = 100) -> np.ndarray:
        """A consistent copy of the whole block (preallocated; valid until the next call)."""
        buf, out = self.buf, self._copy
        for _ in range(tries):
            s0 = buf[SEQ]
            if s0 % 2.0 == 0.0:
                np.copyto(out, buf)
                if buf[SEQ] == s0:
                    return out
        np.copyto(out, buf)  # the writer died mid-write: the last values are still the best guess
        return out

    def read_wrench(self, out: np.ndarray) -> None:
        """The latest wrench into ``out`` (6,), without allocating; retries a torn read."""
        buf = self.buf
        for _ in range(100):
            s0 = buf[SEQ]
            if s0 % 2.0 == 0.0:
                out[:] = buf[WRENCH]
                if buf[SEQ] == s0:
                    return
        out[:] = buf[WRENCH]

    def request_reset(self, seed: int) -> int:
        """Ask the simulator to lay out episode ``seed``; returns the request number to wait for."""
        req = int(self.buf[RESET_REQUEST]) + 1
        self.buf[RESET_SEED] = float(seed)
        self.buf[RESET_REQUEST] = float(req)  # last: the simulator acts on a change of this field
        return req

    def request_start(self) -> int:
        """Tell the simulator the episode starts now (the mark is restored, as after the scene's
        settling); returns the request number to wait for."""
        req = int(self.buf[START_REQUEST]) + 1
        self.buf[START_REQUEST] = float(req)
        return req

    def close(self) -> None:
        del self.buf
        close_block(self._shm, self.owner)
