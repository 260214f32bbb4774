"""openpi websocket protocol: our codec, client and server against openpi's own implementations.

Interop tests use the real ``openpi_client`` package (``pip install --no-deps openpi-client``) and
are skipped when it is absent; everything else runs on ``websockets`` + ``msgpack`` alone.
"""

from __future__ import annotations

import socket
import threading
import time
import types
import urllib.request
from typing import Any

import msgpack
import numpy as np
import pytest

from compliantvla.envs.base import Observation
from compliantvla.policies import msgpack_numpy
from compliantvla.policies import openpi as openpi_mod
from compliantvla.policies.base import ActionChunk, PolicyError
from compliantvla.policies.openpi import OpenPIClient, libero_obs_to_openpi
from compliantvla.policies.replay import ReplayPolicy, save_replay
from compliantvla.policies.server import PolicyServer, load_policy_spec

websockets_sync_server = pytest.importorskip("websockets.sync.server")
websockets_sync_client = pytest.importorskip("websockets.sync.client")
ConnectionClosed = pytest.importorskip("websockets.exceptions").ConnectionClosed

# Fast-failing client settings for tests.
FAST = {"connect_tries": 3, "connect_backoff_s": 0.01, "connect_backoff_max_s": 0.02, "open_timeout_s": 2.0}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def dtype_cases() -> dict[str, Any]:
    """Every dtype openpi's LIBERO/ALOHA/DROID paths send, in the shapes they use."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
    return {
        "image_u8": image,
        "image_rotated_view_u8": image[::-1, ::-1],  # non-contiguous view
        "actions_f32": rng.standard_normal((50, 7)).astype(np.float32),
        "state_f64": rng.standard_normal(8),
        "ids_i32": np.arange(-6, 6, dtype=np.int32).reshape(3, 4),
        "ids_i64": np.array([0, -1, 2**40], dtype=np.int64),
        "mask_bool": np.array([[True, False, True], [False, False, True]]),
        "empty_f32": np.zeros((0, 7), dtype=np.float32),
        "zero_d_f64": np.array(3.25),
        "special_f64": np.array([np.nan, np.inf, -np.inf]),
        "scalar_f32": np.float32(1.5),
        "scalar_i64": np.int64(-7),
        "scalar_bool": np.bool_(True),
        "nested": {"list": [np.arange(3, dtype=np.int32), "text", 1, 2.5, None]},
        "prompt": "open the middle drawer of the cabinet",
    }


def assert_same(expected: Any, actual: Any, path: str = "") -> None:
    """Same structure, same types, same dtypes and shapes, same values (NaN == NaN)."""
    if isinstance(expected, np.ndarray):
        assert isinstance(actual, np.ndarray), f"{path}: {type(actual)}"
        assert actual.dtype == expected.dtype, f"{path}: {actual.dtype} != {expected.dtype}"
        assert actual.shape == expected.shape, f"{path}: {actual.shape} != {expected.shape}"
        assert np.array_equal(actual, expected, equal_nan=expected.dtype.kind == "f"), path
    elif isinstance(expected, np.generic):
        assert type(actual) is type(expected), f"{path}: {type(actual)} != {type(expected)}"
        assert actual == expected, path
    elif isinstance(expected, dict):
        assert isinstance(actual, dict) and set(actual) == set(expected), f"{path}: keys differ"
        for key in expected:
            assert_same(expected[key], actual[key], f"{path}/{key}")
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(actual) == len(expected), path
        for i, (e, a) in enumerate(zip(expected, actual, strict=True)):
            assert_same(e, a, f"{path}[{i}]")
    else:
        assert type(actual) is type(expected) and actual == expected, f"{path}: {actual!r} != {expected!r}"


class EchoPolicy:
    """Answers a fixed (10, 7) chunk and echoes the decoded request back."""

    name = "echo"

    def __init__(self) -> None:
        self.requests: list[dict[str, Any]] = []

    def reset(self, seed: int) -> None:
        pass

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self.requests.append(obs)
        return {"actions": np.full((10, 7), 0.25, dtype=np.float32), "echo": obs}


class ScriptedPolicy:
    """Answers ``replies`` in order; an Exception in the list is raised instead of answered."""

    name = "scripted"

    def __init__(self, *replies: Any, delay_s: float = 0.0) -> None:
        self.replies = list(replies)
        self.delay_s = delay_s
        self.calls = 0

    def reset(self, seed: int) -> None:
        pass

    def infer(self, obs: dict[str, Any]) -> Any:
        reply = self.replies[min(self.calls, len(self.replies) - 1)]
        self.calls += 1
        if self.delay_s and self.calls == 1:
            time.sleep(self.delay_s)
        if isinstance(reply, Exception):
            raise reply
        return reply


def ok_reply(horizon: int = 10) -> dict[str, Any]:
    return {"actions": np.zeros((horizon, 7))}


def make_observation(**images: np.ndarray) -> Observation:
    return Observation(
        step=0,
        time_s=0.0,
        instruction="push the plate to the front of the stove",
        ee_pos_base_m=np.zeros(3),
        ee_rot_base=np.eye(3),
        gripper_opening_m=0.04,
        wrench_base_n=np.zeros(6),
        state=np.arange(8, dtype=np.float64) * 0.1,
        images=dict(images),
    )


# --- codec ---------------------------------------------------------------------------------------


def test_codec_round_trip_every_dtype() -> None:
    cases = dtype_cases()
    decoded = msgpack_numpy.unpackb(msgpack_numpy.packb(cases))
    assert_same(cases, decoded)
    decoded["image_u8"][0, 0, 0] ^= 1  # decoded arrays are writable copies
    assert decoded["image_u8"][0, 0, 0] != cases["image_u8"][0, 0, 0]


@pytest.mark.parametrize(
    "bad",
    [
        np.array([1 + 2j]),
        np.complex64(1j),
        np.array([object()], dtype=object),
        np.zeros(2, dtype=[("a", "<f4")]),
    ],
    ids=["complex_array", "complex_scalar", "object", "structured"],
)
def test_codec_refuses_object_void_complex_on_encode(bad: Any) -> None:
    with pytest.raises(ValueError, match="unsupported numpy dtype"):
        msgpack_numpy.packb({"x": bad})


@pytest.mark.parametrize("dtype_str", ["<c16", "|O", "|V8"])
def test_codec_refuses_object_void_complex_on_decode(dtype_str: str) -> None:
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": dtype_str, b"shape": [1]})
    with pytest.raises(ValueError, match="unsupported numpy dtype"):
        msgpack_numpy.unpackb(frame)


def test_codec_rejects_payload_of_wrong_length() -> None:
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 12, b"dtype": "<f4", b"shape": [2, 2]})
    with pytest.raises(ValueError, match="12 bytes"):
        msgpack_numpy.unpackb(frame)


def test_codec_is_byte_identical_to_openpi() -> None:
    theirs = pytest.importorskip("openpi_client.msgpack_numpy")
    cases = dtype_cases()
    for key, value in cases.items():
        assert msgpack_numpy.packb(value) == theirs.packb(value), key
    # and each side decodes the other's bytes to the same arrays
    assert_same(cases, msgpack_numpy.unpackb(theirs.packb(cases)))
    assert_same(cases, theirs.unpackb(msgpack_numpy.packb(cases)))


# --- (a) our server, openpi's real client --------------------------------------------------------


def test_our_server_with_openpi_client_round_trip() -> None:
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    policy = EchoPolicy()
    metadata = {"action_horizon": 10, "norm_mean": np.arange(7, dtype=np.float32)}
    with PolicyServer(policy, port=0, metadata=metadata) as server:
        client = wcp.WebsocketClientPolicy("127.0.0.1", server.port)
        assert_same(metadata, client.get_server_metadata())
        cases = dtype_cases()
        reply = client.infer(cases)
        assert_same(cases, policy.requests[-1])  # server side decoded what openpi sent
        assert_same(cases, reply["echo"])  # openpi decoded what our server sent
        assert_same(np.full((10, 7), 0.25, dtype=np.float32), reply["actions"])
        assert reply["server_timing"]["infer_ms"] >= 0.0
        assert "prev_total_ms" in client.infer({"prompt": "again"})["server_timing"]


def test_our_server_serves_action_chunks_and_api_key_to_openpi_client(tmp_path) -> None:
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    chunks = [np.linspace(-1, 1, 70).reshape(10, 7), np.full((5, 7), 0.5)]
    path = save_replay(tmp_path / "run.json", chunks)
    with PolicyServer(load_policy_spec(f"replay:{path}"), port=0, api_key="s3cret") as server:
        client = wcp.WebsocketClientPolicy(f"ws://127.0.0.1:{server.port}", api_key="s3cret")
        assert client.get_server_metadata() == {"policy_name": "replay:run.json"}
        for chunk in chunks:
            assert_same(chunk, client.infer({"prompt": "x"})["actions"])
        # exhausted replay -> a text frame, which openpi's client reports as RuntimeError
        with pytest.raises(RuntimeError, match="replay exhausted"):
            client.infer({"prompt": "x"})


# --- (b) our client, a server on openpi's own codec ----------------------------------------------


class OpenpiCodecServer:
    """A minimal openpi-protocol server written with websockets + openpi_client.msgpack_numpy."""

    def __init__(self, codec: Any, metadata: dict[str, Any], actions: np.ndarray) -> None:
        self.codec, self.metadata, self.actions = codec, metadata, actions
        self.requests: list[Any] = []
        self._server = websockets_sync_server.serve(
            self._handle, "127.0.0.1", 0, compression=None, max_size=None
        )
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, ws: Any) -> None:
        packer = self.codec.Packer()
        ws.send(packer.pack(self.metadata))
        for message in ws:
            obs = self.codec.unpackb(message)
            self.requests.append(obs)
            ws.send(packer.pack({"actions": self.actions, "echo": obs, "policy_timing": {"infer_ms": 1.0}}))

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5)


@pytest.fixture
def openpi_codec_server():
    codec = pytest.importorskip("openpi_client.msgpack_numpy")
    actions = np.arange(350, dtype=np.float32).reshape(50, 7) / 350.0
    server = OpenpiCodecServer(codec, {"action_horizon": 50, "stats": np.ones(8)}, actions)
    yield server
    server.close()


def test_our_client_with_openpi_codec_server(openpi_codec_server: OpenpiCodecServer) -> None:
    server = openpi_codec_server
    with OpenPIClient(port=server.port, **FAST) as client:
        assert_same(server.metadata, client.metadata)
        cases = dtype_cases()
        chunk = client.infer(cases)
        assert isinstance(chunk, ActionChunk)
        assert_same(cases, server.requests[-1])  # openpi decoded what we sent
        assert_same(cases, chunk.info["echo"])  # we decoded what openpi sent
        assert chunk.actions.shape == (50, 7) and chunk.actions.dtype == np.float64
        np.testing.assert_array_equal(chunk.actions, server.actions.astype(np.float64))
        assert chunk.info["policy_timing"] == {"infer_ms": 1.0}
        assert 0.0 < chunk.latency_s < 5.0


def test_our_client_sends_libero_observation_keys(openpi_codec_server: OpenpiCodecServer) -> None:
    rng = np.random.default_rng(1)
    obs = make_observation(
        overview=rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
        wrist=rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
    )
    with OpenPIClient(port=openpi_codec_server.port, **FAST) as client:
        client.infer(obs)
    sent = openpi_codec_server.requests[-1]
    assert set(sent) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
    for key in ("observation/image", "observation/wrist_image"):
        assert sent[key].shape == (224, 224, 3) and sent[key].dtype == np.uint8
    assert_same(obs.state, sent["observation/state"])
    assert sent["prompt"] == obs.instruction


def test_libero_adapter_matches_openpi_image_preprocessing() -> None:
    image_tools = pytest.importorskip("openpi_client.image_tools")
    rng = np.random.default_rng(2)
    overview = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # LIBERO render size
    wrist = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)  # non-square: padded
    # raw robosuite renders, as openpi's examples/libero/main.py receives them: it rotates them by
    # 180 degrees, then resize_with_pad to 224
    out = libero_obs_to_openpi(make_observation(overview=overview, wrist=wrist), rotate_180=True)
    expected_overview = image_tools.resize_with_pad(np.ascontiguousarray(overview[::-1, ::-1]), 224, 224)
    expected_wrist = image_tools.resize_with_pad(np.ascontiguousarray(wrist[::-1, ::-1]), 224, 224)
    np.testing.assert_array_equal(out["observation/image"], expected_overview)
    np.testing.assert_array_equal(out["observation/wrist_image"], expected_wrist)


def test_libero_adapter_layout_and_checks() -> None:
    upright = np.zeros((224, 224, 3), dtype=np.uint8)
    upright[0, 0] = 255  # top-left marker
    obs = make_observation(overview=upright, wrist=upright.astype(np.float32) / 255.0)
    out = libero_obs_to_openpi(obs, rotate_180=True)
    assert out["observation/image"][-1, -1, 0] == 255 and out["observation/image"][0, 0, 0] == 0  # rotated
    assert (
        out["observation/wrist_image"].dtype == np.uint8 and out["observation/wrist_image"][-1, -1, 0] == 255
    )
    kept = libero_obs_to_openpi(obs, prompt="p")  # default: Observation images are upright
    np.testing.assert_array_equal(kept["observation/image"], upright)
    assert (
        kept["observation/wrist_image"].dtype == np.uint8 and kept["observation/wrist_image"][0, 0, 0] == 255
    )
    assert kept["prompt"] == "p" and kept["observation/state"].shape == (8,)
    with pytest.raises(ValueError, match="wrist"):
        libero_obs_to_openpi(make_observation(overview=upright))


def test_library_client_sends_what_the_cli_path_sends_for_a_libero_observation() -> None:
    """A library user's ``OpenPIClient`` with its defaults and the CLI's ``--policy openpi`` (the
    factory, given a LIBERO env) send the same request for the same LIBERO observation: the upright
    images resized, not rotated a second time (what the CLI sent before the defaults changed)."""
    from types import SimpleNamespace

    from compliantvla.formats import ImpedanceRange, TaskSpec
    from compliantvla.policies.factory import PolicySpec, make_policy

    rng = np.random.default_rng(3)
    overview = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # LIBERO's render size, upright
    wrist = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    obs = make_observation(overview=overview, wrist=wrist)
    task = TaskSpec(
        "T3", obs.instruction, 220, 20.0, 500.0, ImpedanceRange(300.0, 1500.0), benchmark="libero"
    )
    policy = EchoPolicy()
    with PolicyServer(policy, port=0) as server:
        with OpenPIClient(port=server.port, **FAST) as library_client:
            library_client.infer(obs)
        cli_client = make_policy(
            PolicySpec(kind="openpi", port=server.port), "T3", env=SimpleNamespace(task=task)
        )
        cli_client.reset(0)
        cli_client.infer(obs)
        cli_client.close()
    sent_by_library, sent_by_cli = policy.requests
    assert_same(sent_by_cli, sent_by_library)
    np.testing.assert_array_equal(
        sent_by_library["observation/image"], openpi_mod.resize_with_pad(overview, 224, 224)
    )
    np.testing.assert_array_equal(
        sent_by_library["observation/wrist_image"], openpi_mod.resize_with_pad(wrist, 224, 224)
    )


# --- (c) error paths -----------------------------------------------------------------------------


def test_no_server_fails_fast_after_bounded_retries(monkeypatch: pytest.MonkeyPatch) -> None:
    port = free_port()
    sleeps: list[float] = []
    fake_time = types.SimpleNamespace(sleep=sleeps.append, perf_counter=time.perf_counter)
    monkeypatch.setattr(openpi_mod, "time", fake_time)
    with pytest.raises(PolicyError, match=rf"no policy server at ws://127\.0\.0\.1:{port} after 6 tries"):
        OpenPIClient(port=port, connect_tries=6, connect_backoff_s=0.5, connect_backoff_max_s=3.0)
    assert sleeps == [0.5, 1.0, 2.0, 3.0, 3.0]  # exponential, capped
    monkeypatch.undo()
    start_s = time.perf_counter()
    with pytest.raises(PolicyError, match="after 3 tries"):
        OpenPIClient(port=port, **FAST)
    assert time.perf_counter() - start_s < 2.0


def test_server_text_error_raises_policy_error_then_reconnects() -> None:
    policy = ScriptedPolicy(RuntimeError("gripper exploded"), ok_reply())
    with PolicyServer(policy, port=0) as server, OpenPIClient(port=server.port, **FAST) as client:
        with pytest.raises(PolicyError, match=r"(?s)error in policy server.*gripper exploded"):
            client.infer({"prompt": "x"})
        assert not client.connected  # openpi servers close after an error
        assert client.infer({"prompt": "x"}).horizon == 10  # next call reconnects
        # like openpi, the server closes with 1011 right after the text frame (one line, not
        # openpi's traceback: tests/test_exposure.py)
        with websockets_sync_client.connect(server.url, compression=None) as ws:
            ws.recv()  # metadata
            ws.send(b"\xc1")  # not msgpack
            assert ws.recv().startswith("RequestError: request is not a valid msgpack frame")
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=2)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        ({"actions": np.zeros((10, 8))}, r"shape \(horizon, 7\), got \(10, 8\)"),
        ({"actions": np.zeros((0, 7))}, r"shape \(horizon, 7\)"),
        ({"action": np.zeros((10, 7))}, "no 'actions'"),
    ],
    ids=["eight_columns", "empty", "missing_key"],
)
def test_wrong_action_shape(reply: dict[str, Any], message: str) -> None:
    with (
        PolicyServer(ScriptedPolicy(reply), port=0) as server,
        OpenPIClient(port=server.port, **FAST) as client,
        pytest.raises(PolicyError, match=message),
    ):
        client.infer({"prompt": "x"})


def test_nan_actions() -> None:
    actions = np.zeros((10, 7), dtype=np.float32)
    actions[2, 3] = np.nan
    policy = ScriptedPolicy({"actions": actions})
    with (
        PolicyServer(policy, port=0) as server,
        OpenPIClient(port=server.port, **FAST) as client,
        pytest.raises(PolicyError, match="non-finite action at row 2, column 3"),
    ):
        client.infer({"prompt": "x"})


def test_connection_dropped_mid_episode_then_reconnect() -> None:
    port = free_port()
    server = PolicyServer(ScriptedPolicy(ok_reply()), port=port).start()
    client = OpenPIClient(port=port, **FAST)
    try:
        assert client.infer({"prompt": "x"}).horizon == 10
        server.stop()  # the server goes away between two queries of an episode
        start_s = time.perf_counter()
        with pytest.raises(PolicyError, match="lost"):
            client.infer({"prompt": "x"})
        assert time.perf_counter() - start_s < 2.0
        server = PolicyServer(ScriptedPolicy(ok_reply(5)), port=port).start()
        client.reset(seed=1)  # reconnects
        assert client.infer({"prompt": "x"}).horizon == 5
    finally:
        client.close()
        server.stop()


def test_connection_cut_without_close_frame() -> None:
    """The server process dies mid-request: TCP closes with no websocket close frame."""

    def handler(ws: Any) -> None:
        ws.send(msgpack_numpy.packb({}))
        ws.recv()
        ws.socket.shutdown(socket.SHUT_RDWR)
        ws.socket.close()

    server = websockets_sync_server.serve(handler, "127.0.0.1", 0, compression=None)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        with (
            OpenPIClient(port=server.socket.getsockname()[1], **FAST) as client,
            pytest.raises(PolicyError, match="lost"),
        ):
            client.infer({"prompt": "x"})
    finally:
        server.shutdown()
        thread.join(timeout=5)


def test_reply_timeout_drops_connection() -> None:
    policy = ScriptedPolicy(ok_reply(10), ok_reply(5), delay_s=0.4)
    with (
        PolicyServer(policy, port=0) as server,
        OpenPIClient(port=server.port, recv_timeout_s=0.1, **FAST) as client,
    ):
        with pytest.raises(PolicyError, match=r"no reply .* within 0\.1 s"):
            client.infer({"prompt": "x"})
        client.recv_timeout_s = 5.0
        # the late 10-row reply must not be taken for this query's answer
        assert client.infer({"prompt": "x"}).horizon == 5


def test_frame_over_size_limit() -> None:
    big_reply = {"actions": np.zeros((200, 7))}  # 11.2 kB
    with (
        PolicyServer(ScriptedPolicy(big_reply), port=0) as server,
        OpenPIClient(port=server.port, max_frame_bytes=4096, **FAST) as client,
    ):
        # reply larger than what the client accepts: the client closes with 1009
        with pytest.raises(PolicyError, match="frame too big for the connection"):
            client.infer({"prompt": "x"})
        # request larger than the client's own limit: refused before sending
        with pytest.raises(PolicyError, match="exceeds max_frame_bytes=4096"):
            client.infer({"image": np.zeros(8192, dtype=np.uint8)})
    policy = ScriptedPolicy(ok_reply())
    with (
        PolicyServer(policy, port=0, max_frame_bytes=4096) as server,
        OpenPIClient(port=server.port, **FAST) as client,
        pytest.raises(PolicyError, match="frame too big for the connection"),
    ):
        # request larger than what the server accepts: the server closes with 1009
        client.infer({"image": np.zeros(8192, dtype=np.uint8)})
    assert policy.calls == 0


def test_wrong_api_key_is_refused_without_retries() -> None:
    with PolicyServer(ScriptedPolicy(ok_reply()), port=0, api_key="s3cret") as server:
        for key in ("wrong", None):
            start_s = time.perf_counter()
            with pytest.raises(PolicyError, match=r"HTTP 401.*API key"):
                OpenPIClient(port=server.port, api_key=key, connect_tries=5, connect_backoff_s=1.0)
            assert time.perf_counter() - start_s < 0.9  # no backoff sleeps: not retried
        with OpenPIClient(port=server.port, api_key="s3cret", **FAST) as client:
            assert client.infer({"prompt": "x"}).horizon == 10
        # /healthz answers without a key
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as response:
            assert response.status == 200 and response.read() == b"OK\n"


# --- replay and policy specs ---------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_replay_file_round_trip_and_exhaustion(tmp_path, suffix: str) -> None:
    chunks = [np.linspace(-1, 1, 35).reshape(5, 7), np.full((10, 7), -0.125), np.eye(7)[:3]]
    path = save_replay(tmp_path / f"run{suffix}", chunks, meta={"policy": "pi05_libero", "seed": 3})
    policy = load_policy_spec(f"replay:{path}")
    assert isinstance(policy, ReplayPolicy) and policy.meta == {"policy": "pi05_libero", "seed": 3}
    for expected in chunks:
        np.testing.assert_array_equal(policy.infer(None).actions, expected)
    with pytest.raises(PolicyError, match="replay exhausted"):
        policy.infer(None)
    policy.reset(seed=0)
    np.testing.assert_array_equal(policy.infer(None).actions, chunks[0])


def test_replay_rejects_bad_chunks(tmp_path) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{"chunks": [[[0, 0, 0, 0, 0, 0, 1]], [[0, 0, 0]]]}')
    with pytest.raises(ValueError, match="chunk 1"):
        ReplayPolicy.from_file(path)


def test_load_policy_spec_module_factory(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "my_policies_mod.py").write_text(
        "import numpy as np\n"
        "from compliantvla.policies.replay import ReplayPolicy\n"
        "def make():\n"
        "    return ReplayPolicy([np.zeros((4, 7))], name='made')\n"
        "NOT_A_POLICY = int\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert load_policy_spec("my_policies_mod:make").name == "made"
    for spec, message in [
        ("no_colon", "must be"),
        ("my_policies_mod:missing", "no attribute"),
        ("no_such_module_xyz:make", "cannot import"),
        ("my_policies_mod:NOT_A_POLICY", "no infer"),
    ]:
        with pytest.raises(ValueError, match=message):
            load_policy_spec(spec)
