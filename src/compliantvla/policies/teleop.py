"""Teleoperation sources: a human at the keyboard or a 3Dconnexion SpaceMouse, behind the policy protocol.

Each source is a :class:`~compliantvla.policies.base.Policy` (``reset(seed)``, ``infer(obs)``), so
``compliantvla record --teleop keyboard|spacemouse`` and ``run --policy
compliantvla.policies.teleop:keyboard`` (``--robot franka`` too) drive it like the stand-ins. It
answers every ``infer`` with a chunk of **one** row ``[dx dy dz drx dry drz gripper]`` (0.05 m /
0.5 rad per unit, relative to the current TCP pose, base frame): the executor then asks again at
the next env step, whatever ``replan_steps`` is (``policies/chunking.py``), so the row is the
operator's input at that step. ``is_local = True``: synchronous, no prefetch.

Keyboard (:class:`KeyboardTeleop`; keys from the controlling terminal, read in cbreak mode by a
thread of their own, :class:`TerminalKeys`; the terminal is restored on exit, on errors and on
Ctrl-C/SIGTERM):

=================  ====================================================================
key                 what
=================  ====================================================================
w / s               +x / -x (base frame: away from / towards the robot's base)
a / d               +y / -y (left / right)
r / f               +z / -z (up / down)
i / k, j / l, u / o  +/- rotation about x, y, z
space               toggle the gripper (-1 open, +1 closed)
+ / -               speed x 1.25 / / 1.25 (translation and rotation together)
Enter               start the episode (at its prompt); end it (kept: the env's verdict)
x                   end the episode and discard it
q                   discard the episode and stop recording
=================  ====================================================================

A key moves its axis by ``step_m`` (rotations ``step_rad``) per env step for ``hold_s`` (0.15 s)
after it arrived, and in at least the next row (env steps slower than ``hold_s`` lose no tap); a
held key repeats through the terminal's auto-repeat, so the row stays on while the repeats come,
and decays to zero ``hold_s`` after the last one (the terminal's repeat delay,
typically 250-600 ms, shows as a short pause after the first step: ``xset r rate 200 30`` shortens
it). Per axis the most recent key wins (opposite keys: the later); different axes add up. A
terminal sends only the last held key's repeats, so a diagonal is two keys tapped in turn.

SpaceMouse (:class:`SpaceMouseTeleop`, ``pyspacemouse``, the ``teleop`` extra, and the system's
hidapi, apt ``libhidapi-hidraw0``): the six axes in ROS convention (x forward, y left, z up; roll,
pitch, yaw about them), each in [-1, 1] with a dead band, full deflection = ``step_m`` / ``step_rad``
per env step (:func:`spacemouse_row`); the left button toggles the gripper, the right one ends the
episode (kept). The terminal's keys (Enter, x, q, +/-) work beside it when there is a terminal.

Episode flow: ``reset(seed)`` prints a prompt and waits for Enter (the arm holds its start pose;
in simulation time stands still), so ``run_episode``'s real-time pacing starts when the operator
does. ``end`` says how the operator ended the episode (:class:`EpisodeEnd`); the recorder ends the
episode through ``OperatorEndedEnv`` (``cli_teleop.py``); without one (``run``), an ended episode
raises ``PolicyError`` at the next ``infer`` (the protocol then holds the arm for 0.5 s).

``metadata`` (``run_episode`` puts it in the record): keys received, rows sent and the key-to-row
latency (from a key's arrival to the first row that carries it) p50/max.
"""

from __future__ import annotations

import atexit
import contextlib
import enum
import os
import queue
import select
import signal
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from compliantvla.formats import POSITION_SCALE_M, ROTATION_SCALE_RAD, ActionChunk, PolicyError

__all__ = [
    "MOTION_KEYS",
    "START_GRIPPER",
    "TELEOP_KINDS",
    "EpisodeEnd",
    "KeyMotion",
    "KeyboardTeleop",
    "SpaceMouseTeleop",
    "TeleopConfig",
    "TeleopDeviceError",
    "TeleopPolicy",
    "TeleopUnavailableError",
    "TerminalKeys",
    "keyboard",
    "make_teleop",
    "motion_row",
    "spacemouse",
    "spacemouse_row",
    "task_config",
]

TELEOP_KINDS = ("keyboard", "spacemouse")
# key -> (row index, sign): translations 0-2 (w/s, a/d, r/f), rotations 3-5 (i/k, j/l, u/o)
MOTION_KEYS: dict[str, tuple[int, float]] = {
    key: (axis, sign)
    for axis, (plus, minus) in enumerate(("ws", "ad", "rf", "ik", "jl", "uo"))
    for key, sign in ((plus, 1.0), (minus, -1.0))
}
KEY_GRIPPER = " "
KEYS_ENTER = ("\n", "\r")
KEY_DISCARD = "x"
KEY_EOF = "\x04"  # Ctrl-D; also what the key thread sends when the terminal (or the device) goes away
KEYS_QUIT = ("q", KEY_EOF)
SPACEMOUSE_BUTTON_KEYS = (KEY_GRIPPER, "\n")  # button i acts as this key: left gripper, right Enter
KEYS_FASTER = ("+", "=")
KEY_SLOWER = "-"
SPEED_FACTOR = 1.25  # per +/- press
# the gripper a task's episode starts with (its stand-in's convention): R2 holds the eraser
START_GRIPPER: dict[str, float] = {"R1": -1.0, "R2": 1.0}
INSTALL_HINT = "pip install -e '.[teleop]' (pyspacemouse) and apt-get install libhidapi-hidraw0"


class EpisodeEnd(enum.StrEnum):
    """How the operator ended an episode."""

    KEEP = "keep"  # Enter (or the SpaceMouse's right button): the env's verdict, kept
    DISCARD = "discard"  # x: left out of the dataset
    QUIT = "quit"  # q (or the terminal closed): discarded, and no further episode


class TeleopUnavailableError(ImportError):
    """A teleop source's library (or the system library under it) is missing; says what to install."""


class TeleopDeviceError(ConnectionError):
    """No device (SpaceMouse) or no terminal (keyboard) to read from."""


@dataclass(frozen=True)
class TeleopConfig:
    """The operator's input scaling.

    Attributes:
        step_m: translation per env step while a key is held (SpaceMouse: at full deflection) [m];
            0.01 m at 20 Hz is 0.2 m/s.
        step_rad: rotation per env step likewise [rad]; 0.05 rad at 20 Hz is 1 rad/s.
        hold_s: a key's row stays on this long after the key arrived [s] (auto-repeat keeps it on).
        start_gripper: the gripper command an episode starts with (-1 open, +1 closed).
        deadband: SpaceMouse axis values with magnitude below this count as 0.
        wait_for_start: ``reset`` waits for Enter before the episode runs.
    """

    step_m: float = 0.01
    step_rad: float = 0.05
    hold_s: float = 0.15
    start_gripper: float = -1.0
    deadband: float = 0.05
    wait_for_start: bool = True

    def __post_init__(self) -> None:
        if not (0.0 < self.step_m <= POSITION_SCALE_M):
            raise ValueError(f"teleop step_m must be in (0, {POSITION_SCALE_M}] m, got {self.step_m:g}")
        if not (0.0 < self.step_rad <= ROTATION_SCALE_RAD):
            raise ValueError(
                f"teleop step_rad must be in (0, {ROTATION_SCALE_RAD}] rad, got {self.step_rad:g}"
            )
        if not self.hold_s > 0.0:
            raise ValueError(f"teleop hold_s must be > 0 s, got {self.hold_s:g}")
        if self.start_gripper not in (-1.0, 1.0):
            raise ValueError(f"teleop start_gripper must be -1 or +1, got {self.start_gripper:g}")


def motion_row(
    presses: Mapping[int, tuple[float, float]],
    now_s: float,
    hold_s: float,
    step_m: float,
    step_rad: float,
    since_s: float | None = None,
) -> np.ndarray:
    """The six motion entries of a row (action units) from the last key per axis.

    ``presses``: row index -> (arrival time [s], sign) of the most recent key for that axis. An
    axis whose key arrived within ``hold_s`` before ``now_s``, or after ``since_s`` (the previous
    row's time: so a tap moves at least one row even when env steps are slower than ``hold_s``),
    moves ``step_m`` (``step_rad``) in its sign's direction; the others are 0.
    """
    row = np.zeros(6)
    for axis, (t_s, sign) in presses.items():
        fresh = since_s is not None and since_s < t_s <= now_s
        if fresh or 0.0 <= now_s - t_s <= hold_s:
            scale = step_m / POSITION_SCALE_M if axis < 3 else step_rad / ROTATION_SCALE_RAD
            row[axis] = sign * scale
    return row


def spacemouse_row(axes: np.ndarray, step_m: float, step_rad: float, deadband: float = 0.05) -> np.ndarray:
    """The six motion entries of a row (action units) from SpaceMouse axes ``[x y z roll pitch yaw]``
    (ROS convention, each in [-1, 1]): clipped, a dead band removed (rescaled so motion starts at 0
    past it), full deflection = ``step_m`` / ``step_rad`` per env step."""
    a = np.clip(np.asarray(axes, dtype=np.float64)[:6], -1.0, 1.0)
    mag = np.maximum(np.abs(a) - deadband, 0.0) / (1.0 - deadband)
    a = np.sign(a) * mag
    return np.concatenate([a[:3] * (step_m / POSITION_SCALE_M), a[3:] * (step_rad / ROTATION_SCALE_RAD)])


class KeyMotion:
    """The most recent motion key per axis, fed from the key thread, read at each env step."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._presses: dict[int, tuple[float, float]] = {}

    def press(self, key: str, time_s: float) -> bool:
        """Note a key that arrived at ``time_s``; False when it is not a motion key."""
        found = MOTION_KEYS.get(key.lower())
        if found is None:
            return False
        axis, sign = found
        with self._lock:
            self._presses[axis] = (time_s, sign)
        return True

    def snapshot(self) -> dict[int, tuple[float, float]]:
        """A copy of the last key per axis."""
        with self._lock:
            return dict(self._presses)

    def clear(self) -> None:
        """Forget every key (a new episode starts at rest)."""
        with self._lock:
            self._presses.clear()


class TerminalKeys:
    """Keys from the controlling terminal, read by a thread of its own in cbreak mode.

    ``open()`` takes ``tty_fd`` when given, standard input when it is a terminal, else ``/dev/tty``;
    puts it in cbreak mode (no line buffering, no echo; Ctrl-C still interrupts) and starts the
    thread, which calls
    ``on_key(char, arrival_time_s)`` (``time.monotonic``) for every character (escape sequences,
    such as the arrow keys', are dropped). ``close()`` stops it and restores the terminal's
    settings; it also runs at interpreter exit and on SIGTERM (turned into ``SystemExit(143)`` so
    that every ``finally`` runs). ``write`` prints to the terminal (prompts, the status line).
    """

    def __init__(self, on_key: Callable[[str, float], None], tty_fd: int | None = None) -> None:
        self.on_key = on_key
        self.tty_fd = tty_fd  # a terminal to use instead (a pseudo-terminal in tests)
        self.fd: int | None = None
        self._own_fd = False
        self._saved: list[Any] | None = None
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = -1, -1
        self._stop = threading.Event()
        self._old_sigterm: Any = None

    def open(self) -> TerminalKeys:
        """Take the terminal (see the class docstring); ``TeleopDeviceError`` when there is none."""
        if self.tty_fd is not None:
            self.fd = self.tty_fd
        elif sys.stdin is not None and sys.stdin.isatty():
            self.fd = sys.stdin.fileno()
        else:
            try:
                self.fd = os.open("/dev/tty", os.O_RDWR | os.O_NOCTTY)
            except OSError as err:
                raise TeleopDeviceError(
                    f"the keyboard teleop needs a terminal: standard input is not one and /dev/tty "
                    f"cannot be opened ({err.strerror})"
                ) from None
            self._own_fd = True
        self._saved = termios.tcgetattr(self.fd)
        atexit.register(self.close)
        if threading.current_thread() is threading.main_thread():
            self._old_sigterm = signal.signal(signal.SIGTERM, _sigterm_to_exit)
        tty.setcbreak(self.fd, termios.TCSANOW)
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._read_loop, name="teleop-keys", daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> TerminalKeys:
        return self.open() if self.fd is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read_loop(self) -> None:
        fd = self.fd
        assert fd is not None
        escape = ""  # "esc" after ESC, "csi" inside ESC [ ... (arrow keys and the like): dropped
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd, self._wake_r], [], [])
                if fd not in ready:
                    continue
                data = os.read(fd, 256)
            except OSError:
                data = b""
            now_s = time.monotonic()
            if not data:  # the terminal closed (hang-up): the operator is gone
                self.on_key(KEY_EOF, now_s)
                return
            for ch in data.decode("utf-8", errors="replace"):
                if ch == "\x1b":
                    escape = "esc"
                    continue
                if escape == "esc":
                    escape = "csi" if ch in "[O" else ""
                    continue
                if escape == "csi":
                    if not (ch.isdigit() or ch == ";"):
                        escape = ""  # the sequence's final character
                    continue
                self.on_key(ch, now_s)

    def write(self, text: str) -> None:
        """Write to the terminal (nothing once it is closed)."""
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.write(self.fd, text.encode())

    def close(self) -> None:
        """Stop the thread and restore the terminal's settings (idempotent)."""
        fd, self.fd = self.fd, None
        if fd is None:
            return
        self._stop.set()
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        if self._saved is not None:
            with contextlib.suppress(termios.error, OSError):
                termios.tcsetattr(fd, termios.TCSADRAIN, self._saved)
        for end in (self._wake_r, self._wake_w):
            if end >= 0:
                with contextlib.suppress(OSError):
                    os.close(end)
        self._wake_r = self._wake_w = -1
        if self._own_fd:
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._old_sigterm is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._old_sigterm)
            self._old_sigterm = None
        atexit.unregister(self.close)


def _sigterm_to_exit(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


@dataclass
class _Stats:
    keys: int = 0
    rows: int = 0
    moving_rows: int = 0
    latencies_s: list[float] = field(default_factory=list)


class TeleopPolicy:
    """What both sources share: the terminal (prompts, Enter/x/q, speed, status), the gripper
    toggle, the episode's end and its statistics. Subclasses give ``_motion(now_s)``."""

    name = "teleop"
    is_local = True  # synchronous: one infer per env step, no prefetch
    needs_images = False

    def __init__(self, config: TeleopConfig | None = None, terminal: bool = True) -> None:
        self.config = config or TeleopConfig()
        self.speed = 1.0  # the +/- factor on step_m and step_rad
        self.gripper = self.config.start_gripper
        self.end: EpisodeEnd | None = None
        self.raise_on_end = True  # no recorder ends the episode for us: the next infer raises
        self._events: queue.SimpleQueue[tuple[str, float]] = queue.SimpleQueue()
        self._stats = _Stats()
        self._pending_s: list[float] = []  # arrival times of motion keys no row carried yet
        self.keys: TerminalKeys | None = None
        if terminal:
            self.keys = TerminalKeys(self._on_key)
            self.keys.open()

    # -- the key thread ------------------------------------------------------------------------

    def _on_key(self, ch: str, time_s: float) -> None:
        self._events.put((ch, time_s))

    def _drain(self) -> list[tuple[str, float]]:
        out = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._events.get_nowait())
        return out

    def say(self, text: str) -> None:
        """Print to the operator's terminal (prompts, the status line); nothing without one."""
        if self.keys is not None:
            self.keys.write(text)

    # -- the policy protocol -------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """A new episode: at rest, the start gripper; waits for Enter when ``wait_for_start``
        (q: ``PolicyError``, ``end`` = QUIT)."""
        self.end = None
        self.gripper = self.config.start_gripper
        self._stats = _Stats()
        self._pending_s = []
        self._clear_motion()
        self._drain()
        if not self.config.wait_for_start:
            return
        self.say(
            f"\nseed {seed}: Enter starts the episode (q quits); keys: w/s a/d r/f move, i/k j/l u/o "
            "rotate, space gripper, +/- speed, Enter ends (kept), x discards\n"
        )
        while True:
            try:
                ch, _ = self._events.get(timeout=0.2)  # a timeout: Ctrl-C interrupts the wait
            except queue.Empty:
                continue
            if ch in KEYS_ENTER:
                break
            if ch in KEYS_QUIT:
                self.end = EpisodeEnd.QUIT
                raise PolicyError("the operator quit before the episode started")
        self._clear_motion()

    def infer(self, obs: Any) -> ActionChunk:
        """One row: the operator's input now (see the module docstring)."""
        now_s = time.monotonic()
        for ch, t_s in self._drain():
            self._control(ch, t_s)
        if self.end is not None and self.raise_on_end:
            raise PolicyError(f"the operator ended the episode ({self.end.value})")
        row = np.zeros(7)
        if self.end is None:
            row[:6] = self._motion(now_s)
        row[6] = self.gripper
        st = self._stats
        st.rows += 1
        if np.any(row[:6]):
            st.moving_rows += 1
            st.latencies_s.extend(now_s - t for t in self._pending_s)
        self._pending_s = []
        return ActionChunk(row[None, :])

    def _control(self, ch: str, t_s: float) -> None:
        st = self._stats
        st.keys += 1
        if self._press(ch, t_s):
            self._pending_s.append(t_s)
        elif ch == KEY_GRIPPER:
            self.gripper = -self.gripper
        elif ch in KEYS_FASTER or ch == KEY_SLOWER:
            factor = SPEED_FACTOR if ch in KEYS_FASTER else 1.0 / SPEED_FACTOR
            top = min(POSITION_SCALE_M / self.config.step_m, ROTATION_SCALE_RAD / self.config.step_rad)
            self.speed = float(np.clip(self.speed * factor, 0.1, top))
        elif self.end is None and ch in KEYS_ENTER:
            self.end = EpisodeEnd.KEEP
        elif self.end is None and ch == KEY_DISCARD:
            self.end = EpisodeEnd.DISCARD
        elif ch in KEYS_QUIT:
            self.end = EpisodeEnd.QUIT

    @property
    def metadata(self) -> dict[str, Any]:
        """This episode's teleop statistics (the record's ``policy_metadata``)."""
        st = self._stats
        lat = np.asarray(st.latencies_s)
        return {
            "teleop": self.name,
            "step_m": self.config.step_m * self.speed,
            "step_rad": self.config.step_rad * self.speed,
            "hold_s": self.config.hold_s,
            "keys": st.keys,
            "rows": st.rows,
            "moving_rows": st.moving_rows,
            "key_to_row_p50_s": float(np.median(lat)) if lat.size else None,
            "key_to_row_max_s": float(lat.max()) if lat.size else None,
            "end": self.end.value if self.end is not None else None,
        }

    def close(self) -> None:
        """Give the terminal (and a device) back."""
        if self.keys is not None:
            self.keys.close()

    # -- per source ----------------------------------------------------------------------------

    def _press(self, ch: str, t_s: float) -> bool:
        return False

    def _clear_motion(self) -> None:
        pass

    def _motion(self, now_s: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class KeyboardTeleop(TeleopPolicy):
    """The keyboard source (the module docstring's key table)."""

    name = "teleop-keyboard"

    def __init__(self, config: TeleopConfig | None = None, terminal: bool = True) -> None:
        self.motion = KeyMotion()
        self._last_row_s: float | None = None  # the previous row's time (a tap moves at least one row)
        super().__init__(config, terminal)

    def _press(self, ch: str, t_s: float) -> bool:
        return self.motion.press(ch, t_s)

    def _clear_motion(self) -> None:
        self.motion.clear()
        self._last_row_s = None

    def _motion(self, now_s: float) -> np.ndarray:
        cfg = self.config
        since_s, self._last_row_s = self._last_row_s, now_s
        return motion_row(
            self.motion.snapshot(),
            now_s,
            cfg.hold_s,
            cfg.step_m * self.speed,
            cfg.step_rad * self.speed,
            since_s,
        )


def _open_spacemouse() -> Any:
    """``pyspacemouse.open`` in ROS convention, non-blocking; one-line errors for what is missing."""
    try:
        import pyspacemouse
    except ImportError:
        raise TeleopUnavailableError(
            f"--teleop spacemouse needs pyspacemouse: {INSTALL_HINT}", name="pyspacemouse"
        ) from None
    try:
        return pyspacemouse.open(nonblocking=True, axis_convention=pyspacemouse.AxisConvention.ROS)
    except RuntimeError as err:
        text = str(err)
        if "HID API" in text:
            raise TeleopUnavailableError(
                f"--teleop spacemouse: pyspacemouse cannot load the system's hidapi: {INSTALL_HINT}",
                name="hidapi",
            ) from None
        raise TeleopDeviceError(
            f"--teleop spacemouse: no SpaceMouse found ({text}); plug one in (and allow access to "
            "its /dev/hidraw* node, e.g. a udev rule for 3Dconnexion, vendor 256f or 046d)"
        ) from None


class SpaceMouseTeleop(TeleopPolicy):
    """The SpaceMouse source: a thread polls the device (non-blocking reads at ``poll_hz``) and keeps
    its latest state; ``infer`` maps it with :func:`spacemouse_row`. Buttons: 0 toggles the gripper,
    1 ends the episode (kept)."""

    name = "teleop-spacemouse"

    def __init__(
        self,
        config: TeleopConfig | None = None,
        terminal: bool = True,
        device: Any = None,
        poll_hz: float = 200.0,
    ) -> None:
        self.device = device if device is not None else _open_spacemouse()
        self._axes = np.zeros(6)
        self._buttons: list[int] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        super().__init__(config, terminal and sys.stdin is not None and sys.stdin.isatty())
        self._period_s = 1.0 / poll_hz
        self._thread = threading.Thread(target=self._poll, name="teleop-spacemouse", daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                st = self.device.read()
            except Exception:  # unplugged: the operator's input is gone
                self._on_key(KEY_EOF, time.monotonic())
                return
            axes = np.array([st.x, st.y, st.z, st.roll, st.pitch, st.yaw], dtype=np.float64)
            buttons = [int(b) for b in st.buttons]
            with self._lock:
                old = self._buttons
                self._axes, self._buttons = axes, buttons
            now_s = time.monotonic()
            for i, key in enumerate(SPACEMOUSE_BUTTON_KEYS):  # a button pressed since the last read
                if i < len(buttons) and buttons[i] and not (i < len(old) and old[i]):
                    self._on_key(key, now_s)

    def _motion(self, now_s: float) -> np.ndarray:
        cfg = self.config
        with self._lock:
            axes = self._axes.copy()
        return spacemouse_row(axes, cfg.step_m * self.speed, cfg.step_rad * self.speed, cfg.deadband)

    def close(self) -> None:
        """Stop polling, close the device and give the terminal back."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        with contextlib.suppress(Exception):
            self.device.close()
        super().close()


def make_teleop(kind: str, config: TeleopConfig | None = None) -> TeleopPolicy:
    """The source ``kind`` names (``TELEOP_KINDS``), opened (terminal, device)."""
    if kind == "keyboard":
        return KeyboardTeleop(config)
    if kind == "spacemouse":
        return SpaceMouseTeleop(config)
    raise ValueError(f"--teleop {kind!r}: expected one of {', '.join(TELEOP_KINDS)}")


def task_config(task: str | None, **fields: Any) -> TeleopConfig:
    """``TeleopConfig(**fields)`` with the start gripper of ``task``'s episodes (``START_GRIPPER``;
    another task, or none: open)."""
    cfg = TeleopConfig(**fields)
    return replace(cfg, start_gripper=START_GRIPPER.get(task or "", cfg.start_gripper))


def keyboard() -> KeyboardTeleop:
    """``--policy compliantvla.policies.teleop:keyboard`` (``run``): the keyboard source with the
    defaults (task from ``COMPLIANTVLA_TELEOP_TASK`` for the start gripper, else open)."""
    return KeyboardTeleop(task_config(os.environ.get("COMPLIANTVLA_TELEOP_TASK")))


def spacemouse() -> SpaceMouseTeleop:
    """``--policy compliantvla.policies.teleop:spacemouse`` (``run``): the SpaceMouse source."""
    return SpaceMouseTeleop(task_config(os.environ.get("COMPLIANTVLA_TELEOP_TASK")))
