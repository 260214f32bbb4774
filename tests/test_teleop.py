"""Teleoperated demonstrations (issue 14 item 7): the keyboard and SpaceMouse sources of
``policies/teleop.py`` and ``compliantvla record --teleop``.

The key -> row mapping and its decay, the SpaceMouse's axes -> row mapping (no device exists here:
only the mapping and the one-line errors are tested), the terminal reader on a real
pseudo-terminal (cbreak mode on, keys with their arrival times, settings restored), and the whole
command driven through a pseudo-terminal that is its controlling terminal: keystrokes written as
the status line shows the env steps, then the LeRobot dataset's actions checked against them
(direction, magnitude, gripper toggle), the episode count (a discarded episode is not counted) and
the terminal's settings after the command exits (also after Ctrl-C).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cli_run import ROOT
from compliantvla.formats import POSITION_SCALE_M, ROTATION_SCALE_RAD, PolicyError
from compliantvla.policies.teleop import (
    MOTION_KEYS,
    EpisodeEnd,
    KeyboardTeleop,
    KeyMotion,
    TeleopConfig,
    TerminalKeys,
    motion_row,
    spacemouse_row,
)

ENV = {"OPENBLAS_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}


# --- the mapping -----------------------------------------------------------------------------------


def test_every_motion_key_moves_one_axis_by_the_step() -> None:
    cfg = TeleopConfig(step_m=0.01, step_rad=0.05)
    seen = set()
    for key, (axis, sign) in MOTION_KEYS.items():
        km = KeyMotion()
        assert km.press(key, 10.0)
        row = motion_row(km.snapshot(), 10.05, cfg.hold_s, cfg.step_m, cfg.step_rad)
        want = np.zeros(6)
        want[axis] = sign * (0.01 / POSITION_SCALE_M if axis < 3 else 0.05 / ROTATION_SCALE_RAD)
        np.testing.assert_allclose(row, want)
        seen.add((axis, sign))
    assert len(seen) == 12  # each axis both ways
    # w is +x (0.2 units = 1 cm), a is +y, r is +z; upper case (Shift) moves the same
    km = KeyMotion()
    km.press("W", 0.0)
    assert motion_row(km.snapshot(), 0.0, 0.15, 0.01, 0.05)[0] == pytest.approx(0.2)
    assert not km.press("z", 0.0) and not km.press(" ", 0.0)


def test_row_decays_after_hold() -> None:
    km = KeyMotion()
    km.press("r", 1.0)
    at = lambda t: motion_row(km.snapshot(), t, 0.15, 0.01, 0.05)[2]  # noqa: E731
    assert at(1.0) == at(1.149) == pytest.approx(0.2)
    assert at(1.151) == 0.0 and at(5.0) == 0.0
    assert at(0.99) == 0.0  # not before it arrived
    km.press("r", 1.1)  # an auto-repeat keeps it on
    assert at(1.2) == pytest.approx(0.2) and at(1.26) == 0.0
    km.press("f", 1.2)  # the opposite key, later: it wins
    assert at(1.25) == pytest.approx(-0.2)
    km.press("w", 1.2)  # another axis adds up
    np.testing.assert_allclose(motion_row(km.snapshot(), 1.25, 0.15, 0.01, 0.05)[:3], [0.2, 0, -0.2])
    km.clear()
    assert not motion_row(km.snapshot(), 1.25, 0.15, 0.01, 0.05).any()
    # env steps slower than the hold: a key that arrived since the previous row still moves it once
    km.press("s", 2.0)
    assert motion_row(km.snapshot(), 2.3, 0.15, 0.01, 0.05, since_s=1.95)[0] == pytest.approx(-0.2)
    assert motion_row(km.snapshot(), 2.6, 0.15, 0.01, 0.05, since_s=2.3)[0] == 0.0


def test_spacemouse_axes_to_row() -> None:
    full = spacemouse_row(np.array([1.0, -1.0, 0.5, 0.0, 0.0, -1.0]), step_m=0.01, step_rad=0.05)
    np.testing.assert_allclose(full[:2], [0.2, -0.2])  # full deflection: step_m per env step
    assert full[2] == pytest.approx(0.2 * (0.5 - 0.05) / 0.95)  # the dead band rescaled away
    assert full[5] == pytest.approx(-0.1) and full[3] == full[4] == 0.0
    assert not spacemouse_row(np.full(6, 0.04), 0.01, 0.05).any()  # inside the dead band
    assert spacemouse_row(np.array([3.0, 0, 0, 0, 0, 0]), 0.01, 0.05)[0] == pytest.approx(0.2)  # clipped


def test_teleop_policy_keys_gripper_speed_end() -> None:
    """The policy side (keys fed as the terminal thread would): one row per infer, gripper toggle,
    speed keys, Enter / x ends, raising at the next infer when no recorder ends the episode."""
    tp = KeyboardTeleop(TeleopConfig(start_gripper=1.0, wait_for_start=False), terminal=False)
    tp.reset(0)
    chunk = tp.infer(None)
    assert chunk.actions.shape == (1, 7) and not chunk.actions[0, :6].any() and chunk.actions[0, 6] == 1.0
    now = time.monotonic()
    for ch in "d ":
        tp._on_key(ch, now)
    row = tp.infer(None).actions[0]
    np.testing.assert_allclose(row, [0, -0.2, 0, 0, 0, 0, -1.0])  # -y, gripper opened
    tp._on_key("+", time.monotonic())
    tp._on_key("u", time.monotonic())
    assert tp.infer(None).actions[0, 5] == pytest.approx(0.1 * 1.25)
    md = tp.metadata
    assert md["keys"] == 4 and md["rows"] == 3 and md["moving_rows"] == 2
    assert 0.0 <= md["key_to_row_max_s"] < 0.1
    tp._on_key("\n", time.monotonic())
    with pytest.raises(PolicyError, match="ended the episode"):
        tp.infer(None)
    assert tp.end is EpisodeEnd.KEEP
    tp.raise_on_end = False
    tp.reset(1)
    assert tp.end is None
    tp._on_key("w", time.monotonic())
    tp._on_key("x", time.monotonic())
    row = tp.infer(None).actions[0]
    assert tp.end is EpisodeEnd.DISCARD and not row[:6].any()  # ended: the arm holds


def test_config_rejects_bad_steps() -> None:
    with pytest.raises(ValueError, match="step_m"):
        TeleopConfig(step_m=0.2)
    with pytest.raises(ValueError, match="hold_s"):
        TeleopConfig(hold_s=0.0)


# --- the terminal ----------------------------------------------------------------------------------


def test_terminal_keys_on_a_pty() -> None:
    """cbreak mode while open (no echo, no line buffering, Ctrl-C still a signal), each key with its
    arrival time, arrow keys dropped, the settings restored on close; key-to-callback latency."""
    master, slave = os.openpty()
    try:
        before = termios.tcgetattr(slave)
        got: list[tuple[str, float]] = []
        arrived = threading.Event()

        def on_key(ch: str, t: float) -> None:
            got.append((ch, t))
            arrived.set()

        keys = TerminalKeys(on_key, tty_fd=slave).open()
        lflag = termios.tcgetattr(slave)[3]
        assert not lflag & termios.ICANON and not lflag & termios.ECHO and lflag & termios.ISIG
        latencies = []
        for ch in "wsa":
            arrived.clear()
            t0 = time.monotonic()
            os.write(master, ch.encode())
            assert arrived.wait(2.0)
            latencies.append(got[-1][1] - t0)
        os.write(master, b"\x1b[A\x1b[1;5Cd")  # arrow keys, then d
        deadline = time.monotonic() + 2.0
        while (not got or got[-1][0] != "d") and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [c for c, _ in got] == ["w", "s", "a", "d"]
        assert max(latencies) < 0.1, latencies
        keys.close()
        assert termios.tcgetattr(slave) == before
        keys.close()  # idempotent
    finally:
        os.close(master)
        os.close(slave)


# --- the command, through a pseudo-terminal ------------------------------------------------------


class PtyCommand:
    """``compliantvla ARGS`` with a pseudo-terminal as its controlling terminal and standard input;
    standard output and error are pipes. A thread keeps reading the terminal's output."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.master, self.slave = os.openpty()
        self.before = termios.tcgetattr(self.slave)
        self.text = ""
        self._lock = threading.Lock()
        slave = self.slave

        def controlling_tty() -> None:  # in the child, after setsid (start_new_session)
            fcntl.ioctl(slave, termios.TIOCSCTTY, 0)

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "compliantvla.cli", *args],
            stdin=self.slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=cwd, env={**os.environ, **ENV}, start_new_session=True, preexec_fn=controlling_tty,
        )  # fmt: skip
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                self.text += data.decode(errors="replace")

    def output(self) -> str:
        with self._lock:
            return self.text

    def wait_for(self, pattern: str, timeout_s: float = 120.0, start: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        regex = re.compile(pattern)
        while time.monotonic() < deadline:
            m = regex.search(self.output(), start)
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.01)
        raise AssertionError(f"no {pattern!r} in the terminal output:\n{self.output()[-3000:]}")

    def wait_step(self, step: int, start: int) -> int:
        """Wait until the status line shows env step >= ``step`` (after offset ``start``)."""
        while True:
            steps = [int(s) for s in re.findall(r"step +(\d+) ", self.output()[start:])]
            if steps and steps[-1] >= step:
                return steps[-1]
            assert self.proc.poll() is None, self.output()[-3000:]
            time.sleep(0.005)

    def key(self, text: str) -> None:
        os.write(self.master, text.encode())

    def finish(self, timeout_s: float = 300.0) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout_s)
        return self.proc.returncode, out, err

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        os.close(self.master)
        os.close(self.slave)


def _load(root: Path):
    from compliantvla.evaluation.lerobot_dataset import import_lerobot

    return import_lerobot()("compliantvla/episodes", root=root)


def test_record_keyboard_on_r2(tmp_path: Path) -> None:
    """Two kept R2 episodes (a discarded one between them), driven key by key; the dataset's rows
    are the keys sent."""
    pytest.importorskip("mujoco")
    pytest.importorskip("lerobot")
    out = tmp_path / "teleop"
    cmd = PtyCommand(
        ["record", "--task", "R2", "--teleop", "keyboard", "--episodes", "2", "--max-steps", "40",
         "--out", str(out)],
        cwd=ROOT,
    )  # fmt: skip
    try:
        # episode 1 (seed 0): w at step 3, space at 10, d at 15, Enter at 22
        start = cmd.wait_for(r"episode 1 of 2\s+seed 0: Enter starts").end()
        cmd.key("\n")
        sent = {}
        for step, key in ((3, "w"), (10, " "), (15, "d"), (22, "\n")):
            sent[key] = cmd.wait_step(step, start)
            cmd.key(key)
        # episode 2 (seed 1): r, then discarded with x
        start = cmd.wait_for(r"seed 0: task_failure ended by the operator .*-> kept").end()
        start = cmd.wait_for(r"seed 1: Enter starts", start=start).end()
        cmd.key("\n")
        cmd.wait_step(2, start)
        cmd.key("r")
        cmd.wait_step(6, start)
        cmd.key("x")
        # episode 3 (seed 2): the second kept one; it runs to its step limit untouched
        start = cmd.wait_for(r"seed 1: task_failure discarded by the operator .*-> discarded").end()
        start = cmd.wait_for(r"episode 2 of 2\s+seed 2: Enter starts", start=start).end()
        cmd.key("\n")
        code, stdout, stderr = cmd.finish()
        assert code == 0, stderr
        after = termios.tcgetattr(cmd.slave)
        assert after == cmd.before  # the terminal as it was: canonical mode and echo on
        assert after[3] & termios.ICANON and after[3] & termios.ECHO
        assert (
            "R2 adaptor teleop keyboard: 2 episodes kept (1 task_failure, 1 timeout), 1 discarded" in stdout
        )
        term = cmd.output()
        assert re.search(
            r"step +\d+  ee 0\.\d{3} -?0\.\d{3} 0\.\d{3} m  F +[-+]\d+\.\d .* N  K \d+ \d+ \d+  ", term
        ), term[-600:]
    finally:
        cmd.close()

    ds = _load(out / "lerobot")
    assert ds.num_episodes == 2 and ds.fps == 20
    rec = json.loads((out / "record.json").read_text())
    eps = rec["episodes"]
    assert [(e["seed"], e["kept"]) for e in eps] == [(0, True), (1, False), (2, True)]
    assert eps[2]["outcome"] == "timeout" and eps[2]["steps"] == 40
    n0 = eps[0]["steps"]
    frames = [ds[k] for k in range(ds.num_frames)]
    actions = np.stack([f["action"].numpy() for f in frames])
    ep_index = np.array([int(f["episode_index"]) for f in frames])
    assert (ep_index == 0).sum() == n0 - 1 and (ep_index == 1).sum() == 39
    a0 = actions[ep_index == 0]  # frame k holds the row of env step k + 1
    moving = np.flatnonzero(np.abs(a0[:, :6]).sum(1))

    # only the keys sent: +x at 0.2 (w), then -y at 0.2 (d); no other axis ever moved
    def only(col: np.ndarray, value: float) -> bool:
        return bool(np.all((col == 0.0) | np.isclose(col, value, atol=1e-6)))

    assert only(a0[:, 0], 0.2) and only(a0[:, 1], -0.2)
    assert not a0[:, 2:6].any()
    x_rows, y_rows = np.flatnonzero(a0[:, 0]), np.flatnonzero(a0[:, 1])
    assert 1 <= len(x_rows) <= 5 and 1 <= len(y_rows) <= 5  # 0.15 s of hold: a few env steps
    assert x_rows.max() < y_rows.min() and len(moving) == len(x_rows) + len(y_rows)
    # each key shows up in a row of the step after the status line that preceded it, or the next
    assert sent["w"] <= x_rows.min() + 1 <= sent["w"] + 3
    assert sent["d"] <= y_rows.min() + 1 <= sent["d"] + 3
    # the gripper: R2 starts closed (the eraser), space opened it once, between w and d
    grip = a0[:, 6]
    flips = np.flatnonzero(np.diff(grip))
    assert grip[0] == 1.0 and grip[-1] == -1.0 and len(flips) == 1
    assert x_rows.max() <= flips[0] + 1 <= y_rows.min()
    # the untouched episode: no motion, the gripper as it starts
    a1 = actions[ep_index == 1]
    assert not a1[:, :6].any() and (a1[:, 6] == 1.0).all()
    md = eps[0]["policy_metadata"]
    assert md["teleop"] == "teleop-keyboard" and md["end"] == "keep"
    assert md["moving_rows"] == len(moving)  # step 0's row (no frame holds it) did not move
    assert 0.0 <= md["key_to_row_p50_s"] <= md["key_to_row_max_s"] < 1.0  # within an env step or so
    assert eps[0]["chunking"] == "sync" and eps[0]["replan_steps"] == 1


def test_record_keyboard_ctrl_c_restores_the_terminal(tmp_path: Path) -> None:
    """Ctrl-C at the start prompt: exit 130 with one line, no traceback, the terminal restored."""
    pytest.importorskip("mujoco")
    pytest.importorskip("lerobot")
    cmd = PtyCommand(
        ["record", "--task", "R2", "--teleop", "keyboard", "--episodes", "1", "--out", str(tmp_path)],
        cwd=ROOT,
    )
    try:
        cmd.wait_for(r"seed 0: Enter starts")
        assert not termios.tcgetattr(cmd.slave)[3] & termios.ICANON  # cbreak while it runs
        cmd.key("\x03")  # Ctrl-C: SIGINT to the foreground process group
        code, _, stderr = cmd.finish(120)
        assert code == 130
        assert stderr.strip().splitlines()[-1] == (
            "compliantvla record: interrupted; the episodes kept so far are written"
        )
        assert "Traceback" not in stderr
        assert termios.tcgetattr(cmd.slave) == cmd.before
    finally:
        cmd.close()


# --- without a terminal or a device: one line ---------------------------------------------------


def _record(args: list[str], tmp_path: Path, without: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """``compliantvla record`` with no terminal at all (standard input /dev/null, a new session);
    ``without``: modules made unimportable first, as ``cli_run.run_cli`` does."""
    argv = ["record", "--task", "R2", "--episodes", "1", "--out", str(tmp_path / "out"), *args]
    blocked = "".join(f"sys.modules[{m!r}] = None; " for m in without)
    code = f"import sys; {blocked}from compliantvla.cli import main; sys.exit(main(sys.argv[1:]))"
    prog = ["-c", code] if without else ["-m", "compliantvla.cli"]
    return subprocess.run(
        [sys.executable, *prog, *argv], capture_output=True, text=True, timeout=120, cwd=ROOT,
        env={**os.environ, **ENV}, stdin=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip


def test_keyboard_without_a_terminal_one_line(tmp_path: Path) -> None:
    pytest.importorskip("lerobot")
    res = _record(["--teleop", "keyboard"], tmp_path)  # no stdin terminal, no controlling terminal
    assert res.returncode == 1, res.stderr
    assert res.stderr.strip() == (
        "compliantvla record: the keyboard teleop needs a terminal: standard input is not one and "
        "/dev/tty cannot be opened (No such device or address)"
    )


def test_spacemouse_without_a_device_one_line(tmp_path: Path) -> None:
    """No SpaceMouse exists here: with pyspacemouse and hidapi it says none was found; without
    hidapi or pyspacemouse, what to install. One line, exit 1, either way."""
    pytest.importorskip("lerobot")
    res = _record(["--teleop", "spacemouse"], tmp_path)
    assert res.returncode == 1, res.stderr
    line = res.stderr.strip()
    assert "\n" not in line and line.startswith("compliantvla record: --teleop spacemouse")
    assert "no SpaceMouse found" in line or "pip install -e '.[teleop]'" in line


def test_spacemouse_without_the_library_names_the_extra(tmp_path: Path) -> None:
    pytest.importorskip("lerobot")
    res = _record(["--teleop", "spacemouse"], tmp_path, without=("pyspacemouse",))
    assert res.returncode == 1, res.stderr
    assert res.stderr.strip() == (
        "compliantvla record: --teleop spacemouse needs pyspacemouse: pip install -e '.[teleop]' "
        "(pyspacemouse) and apt-get install libhidapi-hidraw0"
    )


def test_robot_record_needs_teleop_and_ip(tmp_path: Path) -> None:
    res = _record(["--robot", "franka"], tmp_path)
    assert res.returncode == 2 and "add --teleop keyboard" in res.stderr
    res = _record(["--robot", "franka", "--teleop", "keyboard"], tmp_path)
    assert res.returncode == 2 and "--robot franka needs --robot-ip" in res.stderr
