"""OpenVLA-OFT adapter: json-numpy codec, the client against a local server that behaves like
``vla-scripts/deploy.py`` (POST /act, json-numpy bodies, "error" with HTTP 200, 422 for non-dicts),
the LIBERO observation/action mapping, bad replies, and one episode through the protocol.

Interop with the real ``json_numpy`` package (``pip install json-numpy``) is tested when it is
installed; everything else runs on the standard library.
"""

from __future__ import annotations

import http.server
import json
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from compliantvla.envs.base import Observation
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies import json_numpy
from compliantvla.policies.base import PolicyError
from compliantvla.policies.openvla_oft import OpenVLAOFTClient, libero_obs_to_oft, oft_actions_to_ours

FAST = {"connect_tries": 3, "connect_backoff_s": 0.01, "connect_backoff_max_s": 0.02, "timeout_s": 5.0}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def oft_reply(horizon: int = 8, gripper: float = 0.0) -> list[np.ndarray]:
    """What OFT's LIBERO server returns: a list of (7,) float32 rows, gripper in [0, 1]."""
    rows = np.tile(np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.05, gripper], dtype=np.float32), (horizon, 1))
    return [rows[i] for i in range(horizon)]


class FakeOFTServer:
    """A stand-in for deploy.py: FastAPI's behaviour reproduced on http.server.

    ``reply`` is called with the decoded payload and returns the list of actions (or raises, then
    the server answers the JSON string "error" with HTTP 200, as deploy.py does). ``raw_reply``
    bytes, when set, are sent as the body instead.
    """

    def __init__(self, reply=None, codec: Any = json_numpy, delay_s: float = 0.0) -> None:
        self.reply = reply or (lambda payload: oft_reply())
        self.codec = codec
        self.delay_s = delay_s
        self.raw_reply: bytes | None = None
        self.raw_status = 200
        self.payloads: list[dict[str, Any]] = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def _send(self, status: int, body: bytes) -> None:
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_POST(self) -> None:
                if self.path != "/act":
                    self._send(404, b'{"detail":"Not Found"}')
                    return
                body = self.rfile.read(int(self.headers["Content-Length"]))
                try:
                    payload = outer.codec.loads(body)
                except ValueError:
                    self._send(422, b'{"detail":"invalid JSON"}')
                    return
                if not isinstance(payload, dict):
                    self._send(422, b'{"detail":[{"msg":"Input should be a valid dictionary"}]}')
                    return
                if outer.delay_s:
                    time.sleep(outer.delay_s)
                if outer.raw_reply is not None:
                    self._send(outer.raw_status, outer.raw_reply)
                    return
                double = "encoded" in payload
                if double:
                    payload = outer.codec.loads(payload["encoded"])
                outer.payloads.append(payload)
                try:
                    action = outer.reply(payload)
                except Exception:
                    self._send(200, b'"error"')
                    return
                text = outer.codec.dumps(action)
                self._send(200, (json.dumps(text) if double else text).encode())

        self._httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = int(self._httpd.server_address[1])
        self._thread = threading.Thread(target=self._httpd.serve_forever, args=(0.02,), daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> FakeOFTServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_observation(size_px: int = 256) -> Observation:
    rng = np.random.default_rng(4)
    return Observation(
        step=0,
        time_s=0.0,
        instruction="Open the middle drawer of the cabinet",
        ee_pos_base_m=np.zeros(3),
        ee_rot_base=np.eye(3),
        gripper_opening_m=0.08,
        wrench_base_n=np.zeros(6),
        state=np.arange(8, dtype=np.float64) * 0.1,
        images={
            "overview": rng.integers(0, 256, (size_px, size_px, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (size_px, size_px, 3), dtype=np.uint8),
        },
    )


def dtype_cases() -> dict[str, Any]:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(32, 24, 3), dtype=np.uint8)
    return {
        "image_u8": image,
        "rotated_view": image[::-1, ::-1],
        "f32": rng.standard_normal((8, 7)).astype(np.float32),
        "f64": rng.standard_normal(8),
        "i64": np.array([0, -1, 2**40]),
        "bool": np.array([True, False]),
        "scalar_f32": np.float32(1.5),
        "empty": np.zeros((0, 7), dtype=np.float32),
        "nested": [np.arange(3, dtype=np.int32), "text", 1, None],
    }


def assert_same(expected: Any, actual: Any) -> None:
    if isinstance(expected, np.ndarray):
        assert isinstance(actual, np.ndarray) and actual.dtype == expected.dtype
        np.testing.assert_array_equal(actual, expected)
    elif isinstance(expected, np.generic):
        assert type(actual) is type(expected) and actual == expected
    elif isinstance(expected, dict):
        assert set(actual) == set(expected)
        for key in expected:
            assert_same(expected[key], actual[key])
    elif isinstance(expected, list):
        assert len(actual) == len(expected)
        for e, a in zip(expected, actual, strict=True):
            assert_same(e, a)
    else:
        assert actual == expected


# --- codec ---------------------------------------------------------------------------------------


def test_json_numpy_round_trip_and_refusals() -> None:
    cases = dtype_cases()
    decoded = json_numpy.loads(json_numpy.dumps(cases))
    assert_same(cases, decoded)
    decoded["f64"][0] = 99.0  # writable copies
    with pytest.raises(ValueError, match="unsupported numpy dtype"):
        json_numpy.dumps({"x": np.array([1j])})
    with pytest.raises(ValueError, match="unsupported numpy dtype"):
        json_numpy.loads('{"__numpy__": "AAAAAAAAAAA=", "dtype": "|O", "shape": [1]}')
    with pytest.raises(ValueError, match="needs 16"):
        json_numpy.loads('{"__numpy__": "AAAAAAAAAAA=", "dtype": "<f4", "shape": [4]}')


def test_json_numpy_matches_the_real_package() -> None:
    real = pytest.importorskip("json_numpy")
    cases = dtype_cases()
    assert_same(cases, real.loads(json_numpy.dumps(cases)))
    assert_same(cases, json_numpy.loads(real.dumps(cases)))
    for key in ("image_u8", "f32", "scalar_f32"):
        assert json.loads(json_numpy.dumps(cases[key])) == json.loads(real.dumps(cases[key])), key


# --- mapping -------------------------------------------------------------------------------------


def test_libero_observation_mapping() -> None:
    obs = make_observation()
    body = libero_obs_to_oft(obs)
    assert set(body) == {"full_image", "wrist_image", "state"}
    # Observation images are upright (what OFT's get_libero_image makes of robosuite's renders):
    # sent as they are, not resized (the server resizes as in training)
    np.testing.assert_array_equal(body["full_image"], obs.images["overview"])
    np.testing.assert_array_equal(body["wrist_image"], obs.images["wrist"])
    assert body["full_image"].dtype == np.uint8 and body["full_image"].flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(body["state"], obs.state)
    # raw robosuite renders (upside down): rotated 180 degrees like OFT's get_libero_image
    raw = libero_obs_to_oft(obs, rotate_180=True)
    np.testing.assert_array_equal(raw["full_image"], obs.images["overview"][::-1, ::-1])
    np.testing.assert_array_equal(raw["wrist_image"], obs.images["wrist"][::-1, ::-1])
    assert raw["full_image"].flags["C_CONTIGUOUS"]
    obs.images.pop("wrist")
    with pytest.raises(ValueError, match="wrist"):
        libero_obs_to_oft(obs)


def test_gripper_mapping_follows_oft_process_action() -> None:
    rows = np.zeros((4, 7))
    rows[:, 6] = [0.0, 0.2, 0.8, 1.0]  # OFT: 0 = close, 1 = open
    out = oft_actions_to_ours(rows)
    np.testing.assert_array_equal(out[:, 6], [1.0, 1.0, -1.0, -1.0])  # ours: +1 closed, -1 open
    rows[1, 6] = np.nan
    with pytest.raises(PolicyError, match="non-finite action at row 1, column 6"):
        oft_actions_to_ours(rows)


# --- client against the fake server --------------------------------------------------------------


@pytest.mark.parametrize("real_codec", [False, True], ids=["our_codec_server", "json_numpy_server"])
def test_client_round_trip(real_codec: bool) -> None:
    codec = pytest.importorskip("json_numpy") if real_codec else json_numpy
    with FakeOFTServer(codec=codec) as server:
        client = OpenVLAOFTClient(port=server.port, **FAST)
        obs = make_observation()
        chunk = client.infer(obs)
        payload = server.payloads[-1]
        assert set(payload) == {"full_image", "wrist_image", "state", "instruction"}
        assert payload["instruction"] == obs.instruction
        np.testing.assert_array_equal(payload["full_image"], obs.images["overview"])  # upright as is
        np.testing.assert_array_equal(payload["state"], obs.state)
        assert chunk.actions.shape == (8, 7) and chunk.actions.dtype == np.float64
        np.testing.assert_allclose(chunk.actions[0, :6], np.float32([0.1, -0.2, 0.3, 0.0, 0.05, -0.05]))
        assert np.all(chunk.actions[:, 6] == 1.0)  # OFT gripper 0 (close) -> ours +1
        assert 0.0 < chunk.latency_s < 5.0 and client.metadata["url"].endswith("/act")


def test_double_encoded_reply_is_accepted() -> None:
    with FakeOFTServer() as server:
        client = OpenVLAOFTClient(port=server.port, **FAST)
        chunk = client.infer({"encoded": json_numpy.dumps({"full_image": np.zeros((2, 2, 3), np.uint8)})})
        assert chunk.horizon == 8


def test_server_not_up_fails_after_bounded_retries() -> None:
    port = free_port()
    start_s = time.perf_counter()
    with pytest.raises(
        PolicyError, match=rf"no OpenVLA-OFT server at http://127\.0\.0\.1:{port}/act after 3 tries"
    ):
        OpenVLAOFTClient(port=port, **FAST)
    assert time.perf_counter() - start_s < 2.0
    lazy = OpenVLAOFTClient(port=port, connect=False, **FAST)  # no probe until reset/infer
    with pytest.raises(PolicyError, match="after 3 tries"):
        lazy.reset(0)


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (lambda p: 1 / 0, "answered 'error'"),
        (lambda p: [np.zeros(8, np.float32)] * 8, r"shape \(horizon, 7\), got \(8, 8\)"),
        (lambda p: [np.full(7, np.nan, np.float32)] * 8, "non-finite action at row 0"),
        (lambda p: [[0.0] * 7, [0.0] * 6], "rows of different lengths"),
        (lambda p: {"actions": 1}, "not a list of actions"),
    ],
    ids=["server_error", "eight_columns", "nan", "ragged", "not_a_list"],
)
def test_bad_replies(reply: Any, message: str) -> None:
    with FakeOFTServer(reply=reply) as server:
        client = OpenVLAOFTClient(port=server.port, **FAST)
        with pytest.raises(PolicyError, match=message):
            client.infer(make_observation(8))


def test_malformed_http_and_size_limits() -> None:
    with FakeOFTServer() as server:
        client = OpenVLAOFTClient(port=server.port, **FAST)
        server.raw_reply = b"<html>502 Bad Gateway</html>"
        with pytest.raises(PolicyError, match="unreadable reply"):
            client.infer(make_observation(8))
        server.raw_reply, server.raw_status = (
            b'{"detail":[{"msg":"Input should be a valid dictionary"}]}',
            422,
        )
        with pytest.raises(PolicyError, match=r"HTTP 422: .*valid dictionary"):
            client.infer(make_observation(8))
        server.raw_reply = None
        small = OpenVLAOFTClient(port=server.port, max_body_bytes=2000, **FAST)
        with pytest.raises(PolicyError, match="exceeds max_body_bytes=2000"):
            small.infer(make_observation(64))  # request too big: refused before sending
        with pytest.raises(PolicyError, match=r"reply from .* exceeds max_body_bytes=200"):
            OpenVLAOFTClient(port=server.port, max_body_bytes=200, **FAST).infer({"state": np.zeros(8)})


def test_reply_timeout() -> None:
    with FakeOFTServer(delay_s=0.5) as server:
        client = OpenVLAOFTClient(port=server.port, **{**FAST, "timeout_s": 0.1})
        with pytest.raises(PolicyError, match=r"within 0\.1 s"):
            client.infer(make_observation(8))


def test_episode_through_the_protocol_and_server_going_away() -> None:
    env = WipeBoard(render=True)
    try:
        with FakeOFTServer(reply=lambda p: oft_reply(gripper=1.0)) as server:
            client = OpenVLAOFTClient(port=server.port, **FAST)
            cfg = ProtocolConfig(max_env_steps=12, replan_steps=8, lookahead_steps=4)
            record, trace, _ = run_episode(env, client, "baseline", 0, None, cfg)
            assert record["outcome"] == "timeout", record["reason"]
            assert record["policy"] == "openvla-oft" and record["chunking"] == "prefetch"
            assert record["policy_metadata"]["server"] == "openvla-oft deploy.py"
            assert server.payloads[0]["full_image"].shape == (224, 224, 3)  # our renders, sent as they are
            assert np.all(trace["gripper"] == -1.0)  # OFT 1 (open) -> ours -1
        # the server is gone: the next episode ends as an error with the reason, nothing raises
        record, _, _ = run_episode(env, client, "adaptor", 1, None, cfg)
        assert record["outcome"] == "error" and "OpenVLA-OFT server" in record["reason"]
        assert np.all(np.isfinite(env.data.ctrl))
    finally:
        env.close()
