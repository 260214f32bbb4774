"""Bad input from a policy server ends the episode as "error" with the reason; nothing crashes a
run. Episode level, on the R2 scene, through our openpi client and the chunk executor; plus the
runner and CLI choosing policies with ``--policy``."""

from __future__ import annotations

import json
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from compliantvla.cli import main
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.evaluation.runner import EvalConfig, run_eval
from compliantvla.policies import msgpack_numpy
from compliantvla.policies.factory import PolicySpec, make_policy
from compliantvla.policies.openpi import OpenPIClient
from compliantvla.policies.replay import save_replay
from compliantvla.policies.server import PolicyServer

ws_server = pytest.importorskip("websockets.sync.server")

FAST = {"connect_tries": 2, "connect_backoff_s": 0.01, "connect_backoff_max_s": 0.02, "open_timeout_s": 2.0}
CFG = ProtocolConfig(max_env_steps=20, replan_steps=5)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def state_only(obs: Any) -> dict[str, Any]:
    return {"observation/state": obs.state, "prompt": obs.instruction}


def client(port: int, **kw: Any) -> OpenPIClient:
    c = OpenPIClient(port=port, obs_adapter=state_only, connect=False, **{**FAST, **kw})
    c.needs_images = False
    return c


class Replies:
    """Answers ``replies`` in order (the last one repeats)."""

    name = "replies"

    def __init__(self, *replies: Any) -> None:
        self.replies, self.calls = list(replies), 0

    def infer(self, obs: Any) -> Any:
        reply = self.replies[min(self.calls, len(self.replies) - 1)]
        self.calls += 1
        return reply


def ok(horizon: int = 10) -> dict[str, Any]:
    return {"actions": np.zeros((horizon, 7))}


class RawServer:
    """A websocket server whose handler misbehaves on purpose."""

    def __init__(self, handler: Any) -> None:
        self._server = ws_server.serve(handler, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = int(self._server.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5)


@pytest.fixture(scope="module")
def env():
    e = WipeBoard(render=False)
    yield e
    e.close()


def assert_error_episode(env: Any, record: dict, trace: dict, message: str) -> None:
    assert record["outcome"] == "error", record
    assert message in record["reason"], record["reason"]
    assert np.all(np.isfinite(env.data.ctrl)) and np.all(np.isfinite(env.data.qpos))
    assert np.all(np.isfinite(trace["wrench_n"])) and np.all(np.isfinite(trace["ee_pos_m"]))


@pytest.mark.parametrize("stage", ["baseline", "adaptor"])
def test_server_not_up(env, stage: str) -> None:
    port = free_port()
    start_s = time.perf_counter()
    record, trace, _ = run_episode(env, client(port), stage, 0, None, CFG)
    assert_error_episode(env, record, trace, f"no policy server at ws://127.0.0.1:{port} after 2 tries")
    assert record["steps"] == 0 and time.perf_counter() - start_s < 5.0


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"actions": np.zeros((10, 8))}, r"shape (horizon, 7), got (10, 8)"),
        ({"actions": np.full((10, 7), np.nan)}, "non-finite action at row 0"),
        ({"no_actions": 1}, "has no 'actions'"),
    ],
    ids=["wrong_shape", "nan", "missing_actions"],
)
def test_bad_chunk_mid_episode(env, bad: dict, message: str) -> None:
    with PolicyServer(Replies(ok(), ok(), bad), port=0) as server:
        record, trace, _ = run_episode(env, client(server.port), "adaptor", 0, None, CFG)
    assert_error_episode(env, record, trace, message)
    assert record["steps"] == 10  # two good chunks of 5 steps ran, the third ends the episode


def test_malformed_frame(env) -> None:
    def handler(ws: Any) -> None:
        ws.send(msgpack_numpy.packb({}))
        ws.recv()
        ws.send(b"\xc1\x00garbage")  # not msgpack

    server = RawServer(handler)
    try:
        record, trace, _ = run_episode(env, client(server.port), "baseline", 0, None, CFG)
    finally:
        server.close()
    assert_error_episode(env, record, trace, "unreadable reply")


def test_connection_dropped_mid_episode(env) -> None:
    """The server process dies after two chunks: TCP closes without a websocket close frame."""

    def handler(ws: Any) -> None:
        ws.send(msgpack_numpy.packb({"policy_name": "dies"}))
        for _ in range(2):
            ws.recv()
            ws.send(msgpack_numpy.packb(ok()))
        ws.recv()
        ws.socket.shutdown(socket.SHUT_RDWR)
        ws.socket.close()

    server = RawServer(handler)
    try:
        start_s = time.perf_counter()
        record, trace, _ = run_episode(env, client(server.port), "adaptor", 0, None, CFG)
    finally:
        server.close()
    assert_error_episode(env, record, trace, "lost")
    assert record["steps"] == 10 and time.perf_counter() - start_s < 10.0
    assert record["policy_metadata"] == {"policy_name": "dies"}


def test_frame_over_size_limit(env) -> None:
    with PolicyServer(Replies(ok(), {"actions": np.zeros((500, 7))}), port=0) as server:
        record, trace, _ = run_episode(
            env, client(server.port, max_frame_bytes=8192), "adaptor", 0, None, CFG
        )
    assert_error_episode(env, record, trace, "frame too big")


# --- runner and CLI ------------------------------------------------------------------------------


def test_policy_spec_validation(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="unknown policy"):
        PolicySpec(kind="pi0")
    with pytest.raises(ValueError, match="--policy-replay"):
        PolicySpec(kind="replay")
    monkeypatch.delenv("CVLA_TEST_KEY", raising=False)
    with pytest.raises(ValueError, match="CVLA_TEST_KEY"):
        PolicySpec(kind="openpi", api_key_env="CVLA_TEST_KEY")
    monkeypatch.setenv("CVLA_TEST_KEY", "s3cret")
    spec = PolicySpec(kind="openpi", api_key_env="CVLA_TEST_KEY")
    assert spec.resolved_port == 8000 and PolicySpec(kind="openvla-oft").resolved_port == 8777
    assert "s3cret" not in json.dumps(spec.describe())
    made = make_policy(spec, "R2")
    assert made._api_key == "s3cret" and not made.connected and made.needs_images  # lazy connect


def test_run_eval_with_a_server_that_is_not_up_records_errors(tmp_path) -> None:
    cfg = EvalConfig(
        tasks=("R2",),
        episodes=1,
        stages=("baseline",),
        protocol=ProtocolConfig(max_env_steps=5),
        policy=PolicySpec(kind="openpi", port=free_port(), connect_tries=1),
    )
    records = run_eval(cfg)
    assert [r["outcome"] for r in records] == ["error"]
    assert "no policy server" in records[0]["reason"] and records[0]["policy"] == "openpi"


def test_cli_run_with_replay_and_openpi_server(tmp_path) -> None:
    chunks = [np.zeros((10, 7)) for _ in range(4)]
    path = save_replay(tmp_path / "chunks.json", chunks)
    out = tmp_path / "replay_run"
    args = ["run", "--task", "R2", "--stage", "baseline", "--max-steps", "10", "--frames-every", "0"]
    assert main([*args, "--out", str(out), "--policy", "replay", "--policy-replay", str(path)]) == 0
    doc = json.loads((out / "episode.json").read_text())
    assert doc["episode"]["policy"] == "replay:chunks.json" and doc["episode"]["chunking"] == "sync"
    assert doc["meta"]["policy_config"] == {"kind": "replay", "replay_path": str(path)}

    metadata = {"policy_name": "pi05_libero-standin", "action_horizon": 10}
    with PolicyServer(load_replay_policy(path), port=0, metadata=metadata) as server:
        out = tmp_path / "openpi_run"
        common = ["--policy", "openpi", "--policy-port", str(server.port), "--out", str(out)]
        assert main([*args, *common]) == 0
    rec = json.loads((out / "episode.json").read_text())["episode"]
    assert rec["outcome"] == "timeout" and rec["steps"] == 10, rec["reason"]
    assert rec["policy"] == "openpi" and rec["policy_metadata"] == metadata
    assert rec["policy_served"] == "pi05_libero-standin"  # the served policy's own name
    assert rec["chunking"] == "prefetch" and rec["policy_requests"] >= 2


def load_replay_policy(path: Any) -> Any:
    from compliantvla.policies.server import load_policy_spec

    return load_policy_spec(f"replay:{path}")


def test_eval_and_run_take_your_policy_by_name(tmp_path) -> None:
    """``--policy MODULE:FACTORY`` and ``--policy replay:PATH``: the spelling ``serve`` takes, in
    eval and run; the results record the policy's own name and the factory."""
    import json
    import os
    import subprocess
    import sys

    (tmp_path / "own_policy.py").write_text(
        "import numpy as np\n"
        "from compliantvla.formats import ActionChunk\n\n"
        "class Down:\n"
        "    name = 'own-down'\n"
        "    def reset(self, seed):\n"
        "        pass\n"
        "    def infer(self, obs):\n"
        "        return ActionChunk(np.tile([0, 0, -0.2, 0, 0, 0, 1.0], (10, 1)))\n\n"
        "def make():\n"
        "    return Down()\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    base = [sys.executable, "-m", "compliantvla.cli"]
    out = tmp_path / "run"
    subprocess.run(
        [
            *base,
            "eval",
            "--tasks",
            "R2",
            "--episodes",
            "1",
            "--max-steps",
            "10",
            "--no-plots",
            "--policy",
            "own_policy:make",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        env=env,
        timeout=300,
    )
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["policy_config"] == {"kind": "module", "factory": "own_policy:make"}
    assert {e["policy"] for e in doc["episodes"]} == {"own-down"}
    assert {e["stage"] for e in doc["episodes"]} == {"baseline", "adaptor"}
    rec = tmp_path / "rec.json"
    rec.write_text(json.dumps({"chunks": [[[0, 0, -0.1, 0, 0, 0, 1.0]] * 10] * 3}))
    done = subprocess.run(
        [
            *base,
            "run",
            "--task",
            "R2",
            "--max-steps",
            "10",
            "--policy",
            f"replay:{rec}",
            "--out",
            str(tmp_path / "one"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "force verdicts" in done.stdout
