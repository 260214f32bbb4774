"""Graceful ends and honest accounting (issue 12 items 2 and 3), on the real R2 scene.

- A policy server process that dies mid-episode: both stages hold the arm for 0.5 s (zero-motion
  rows, a ``hold`` segment in the trace) and the episode ends as ``error`` with the reason; ``run``
  exits 1 with that reason on one line.
- ``eval`` killed with SIGKILL: its pool workers exit too.
- Coach accounting: the env steps each advice source drove, a request in flight at the end, and the
  ``coach`` field naming what actually drove the gains.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from compliantvla.coach.base import Advice, CoachInput
from compliantvla.coach.rules import RuleCoach
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.openpi import OpenPIClient

pytest.importorskip("websockets.sync.server")

FAST = {"connect_tries": 3, "connect_backoff_s": 0.05, "connect_backoff_max_s": 0.1, "open_timeout_s": 5.0}

# A policy that lifts the TCP at the largest row, then its process dies in the middle of a request
# (os._exit: no close frame, no reply), as a server killed with -9 mid-chunk.
DYING_POLICY = """
import os
import numpy as np
from compliantvla.formats import ActionChunk

class LiftThenDie:
    name = "lift-then-die"
    def __init__(self):
        self.calls = 0
    def reset(self, seed):
        pass
    def infer(self, obs):
        self.calls += 1
        if self.calls > {chunks}:
            os._exit(1)
        return ActionChunk(np.tile([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0], (10, 1)))

def make():
    return LiftThenDie()
"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _pythonpath(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}


def serve_dying_policy(tmp_path: Path, chunks: int) -> tuple[subprocess.Popen, int]:
    """``compliantvla serve --policy dying_policy:make`` in its own process; waits until it listens."""
    (tmp_path / "dying_policy.py").write_text(DYING_POLICY.replace("{chunks}", str(chunks)))
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "compliantvla.cli",
            "serve",
            "--policy",
            "dying_policy:make",
            "--port",
            str(port),
        ],
        env=_pythonpath(tmp_path),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return proc, port
        if proc.poll() is not None:
            raise RuntimeError(f"serve exited with {proc.returncode}")
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("serve did not listen within 60 s")


def state_only(obs: Any) -> dict[str, Any]:
    return {"observation/state": obs.state, "prompt": obs.instruction}


@pytest.fixture(scope="module")
def env():
    e = WipeBoard(render=False)
    yield e
    e.close()


@pytest.mark.parametrize("stage", ["baseline", "adaptor"])
def test_policy_server_killed_mid_chunk_holds_then_errors(env, tmp_path: Path, stage: str) -> None:
    proc, port = serve_dying_policy(tmp_path, chunks=3)
    try:
        client = OpenPIClient(port=port, obs_adapter=state_only, connect=False, **FAST)
        client.needs_images = False
        record, trace, _ = run_episode(env, client, stage, 0, None, ProtocolConfig(max_env_steps=60))
    finally:
        proc.kill()
        proc.wait(10)
    assert record["outcome"] == "error" and record["reason"].startswith("policy: "), record["reason"]
    assert record["steps"] == 15  # three chunks at replan_steps=5, then the server is gone
    assert record["hold_steps"] == 10  # 0.5 s at 20 Hz
    n = record["steps"] + record["hold_steps"]
    assert trace["time_s"].shape == (n,) and trace["hold"].tolist() == [False] * 15 + [True] * 10
    assert np.all(trace["gripper"][15:] == -1.0)  # the gripper stays as last commanded
    # the arm was moving at the largest row when the policy was lost, and the hold stops it
    assert record["hold_start_speed_m_per_s"] > 0.05, record["hold_start_speed_m_per_s"]
    assert record["hold_end_speed_m_per_s"] < 0.2 * record["hold_start_speed_m_per_s"], record
    held = trace["ee_pos_m"][15:]
    assert np.ptp(held[-5:], axis=0).max() < 0.003  # still over the hold's last 0.25 s
    assert np.all(np.isfinite(trace["wrench_n"])) and np.all(np.isfinite(env.data.ctrl))
    assert max(record["peak_force_n"]) < 30.0 and max(record["peak_force_physics_n"]) < 30.0


def test_cli_run_exits_1_with_the_reason_when_the_policy_dies(tmp_path: Path) -> None:
    proc, port = serve_dying_policy(tmp_path, chunks=1)
    try:
        run = subprocess.run(
            [
                sys.executable, "-m", "compliantvla.cli", "run", "--task", "R2", "--stage", "baseline",
                "--max-steps", "40", "--frames-every", "0", "--policy", "openpi", "--policy-port", str(port),
                "--out", str(tmp_path / "run"),
            ],
            capture_output=True, text=True, timeout=300, env=_pythonpath(tmp_path),
        )  # fmt: skip
    finally:
        proc.kill()
        proc.wait(10)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "Traceback" not in run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("compliantvla run: error in R2 baseline")]
    assert len(lines) == 1 and "policy: " in lines[0], run.stderr
    rec = json.loads((tmp_path / "run" / "episode.json").read_text())["episode"]
    assert rec["outcome"] == "error" and rec["hold_steps"] == 10


def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc: no psutil needed)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_eval_killed_with_sigkill_takes_its_workers_with_it(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "compliantvla.cli", "eval", "--tasks", "R2", "--episodes", "6",
            "--stages", "baseline", "--workers", "2", "--no-plots", "--out", str(tmp_path / "eval"),
        ],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120.0
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:
            workers = _children(proc.pid)
            time.sleep(0.2)
        assert len(workers) >= 2, "the pool never started"
        time.sleep(1.0)  # inside their first episodes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.1)
        left = [w for w in workers if _alive(w)]
    finally:
        for w in _children(proc.pid):
            os.kill(w, signal.SIGKILL)
    assert not left, f"pool workers {left} outlived the killed eval"


# --- coach accounting ------------------------------------------------------------------------


class FailingCoach:
    """Every request fails (a VLM endpoint answering garbage)."""

    name = "vlm:broken"
    needs_images = False

    def advise(self, inp: CoachInput) -> Advice:
        raise RuntimeError("garbage")


class StuckCoach:
    """The first request never returns within the episode (a hung HTTP call)."""

    name = "vlm:stuck"
    needs_images = False

    def __init__(self) -> None:
        self.release = threading.Event()

    def advise(self, inp: CoachInput) -> Advice:
        self.release.wait(30.0)
        return RuleCoach().advise(inp)


def zero_policy() -> Any:
    from compliantvla.policies.base import Policy  # noqa: F401  (the protocol the stand-in meets)

    class Still:
        name = "still"
        is_local = True

        def reset(self, seed: int) -> None:
            pass

        def infer(self, obs: Any) -> Any:
            from compliantvla.formats import ActionChunk

            return ActionChunk(np.zeros((10, 7)))

    return Still()


CFG = ProtocolConfig(max_env_steps=60)  # 3 s of episode time: six coach periods


def test_offline_coach_drives_its_episode(env) -> None:
    from compliantvla.coach.factory import build_coach

    coach = build_coach("offline", "R2", 0)
    record, _trace, _ = run_episode(env, zero_policy(), "adaptor", 0, coach, CFG)
    stats = record["coach_stats"]
    by_source = stats["steps_by_source"]
    assert sum(by_source.values()) == record["steps"] == 60
    assert by_source["coach"] >= 55 and by_source["stale_coach"] == 0, by_source
    assert record["coach"] == record["coach_configured"] == coach.name
    assert stats["in_flight_at_end"] in (0, 1) and stats["share_by_source"]["coach"] > 0.9


def test_a_coach_that_always_fails_is_named_as_its_fallback(env) -> None:
    record, _, _ = run_episode(env, zero_policy(), "adaptor", 0, FailingCoach(), CFG)
    stats = record["coach_stats"]
    assert stats["replies"] == 0 and stats["failures"] == {"RuntimeError": stats["requests"]} != {}
    assert stats["steps_by_source"] == {"coach": 0, "stale_coach": 0, "fallback": 60}
    assert record["coach"] == "fallback:offline-rules-v1" and record["coach_configured"] == "vlm:broken"


def test_a_request_in_flight_at_the_end_is_counted(env) -> None:
    coach = StuckCoach()
    try:
        record, _, _ = run_episode(env, zero_policy(), "adaptor", 0, coach, CFG)
    finally:
        coach.release.set()
    stats = record["coach_stats"]
    assert stats["requests"] == 1 and stats["replies"] == 0 and stats["timeouts"] == 0
    assert stats["in_flight_at_end"] == 1
    assert stats["steps_by_source"]["fallback"] == 60 and record["coach"] == "fallback:offline-rules-v1"
