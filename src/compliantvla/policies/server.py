"""A policy server speaking openpi's websocket protocol (what ``compliantvla serve`` runs).

Protocol, as openpi's ``WebsocketPolicyServer`` (``src/openpi/serving/websocket_policy_server.py``):

- on connect the server sends the metadata (one binary msgpack frame);
- per binary request frame (a msgpack observation dict) it answers one binary frame, the policy's
  reply plus ``"server_timing": {"infer_ms", "prev_total_ms"}``;
- if anything fails (undecodable request, a request that is not a map, ``policy.infer`` raising,
  an unencodable reply) it sends a text frame and closes the connection with code 1011 (internal
  error). openpi sends ``traceback.format_exc()`` there; this server sends one line,
  ``"<ExceptionType>: <message>"``, with no traceback and no source paths (what a client learns of
  the server's code), and logs the traceback on the server side for policy failures;
- ``GET /healthz`` answers ``200 OK`` (no API key needed), for load balancers and readiness checks.

Beyond openpi: with ``api_key`` set, the websocket handshake must carry ``Authorization: Api-Key
<key>`` (the header openpi's client sends) or is refused with HTTP 401; requests larger than
``max_frame_bytes`` close the connection with code 1009. ``host`` defaults to 127.0.0.1 (openpi
binds 0.0.0.0): pass ``host="0.0.0.0"`` to serve a robot on another machine.

The served policy's ``infer`` receives the decoded request dict (for openpi clients the LIBERO keys
``observation/image``, ``observation/wrist_image``, ``observation/state``, ``prompt``) and returns
either an :class:`ActionChunk` (sent as ``{"actions": (H, 7) float64}``) or a dict, sent as is.
Calls to ``infer`` are serialised with a lock: policies need not be thread-safe, and, as in openpi's
single-event-loop server, one connection's inference never overlaps another's.

Per-connection state: each connection is served by its own policy object, so one client cannot
advance (or reset) another's. With ``policy_factory`` the server calls it once per connection; with
a ``policy`` that has a ``for_connection()`` method (``ReplayPolicy``: its own replay cursor) the
server calls that; any other ``policy`` is shared by every connection, as in openpi (a model with
no per-client state, loaded once).
"""

from __future__ import annotations

import hmac
import http
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from compliantvla.formats import ActionChunk
from compliantvla.policies import msgpack_numpy
from compliantvla.policies.factory import load_named_policy
from compliantvla.policies.openpi import DEFAULT_MAX_FRAME_BYTES

logger = logging.getLogger(__name__)

_CLOSE_INTERNAL_ERROR = 1011
_ERROR_CLOSE_REASON = "Internal server error. Error included in previous frame."
_MAX_ERROR_CHARS = 500  # one line, bounded: a hostile frame must not make the server echo megabytes


class RequestError(ValueError):
    """A request frame the protocol does not allow (text, not msgpack, not a map): the client's fault."""


def load_policy_spec(spec: str) -> Any:
    """Build the policy a ``replay:PATH`` or ``MODULE:FACTORY`` spec names (``factory.load_named_policy``).

    Built once, when the server starts (a model loads once); served per connection as the module
    docstring says (a replay gets a cursor per connection through ``for_connection``)."""
    return load_named_policy(spec)


def error_line(exc: BaseException) -> str:
    """What a client is told of a failure: ``"<ExceptionType>: <message>"`` on one bounded line.

    Never the traceback (openpi sends ``traceback.format_exc()``, which names the server's source
    files and code lines); the exception's own message is kept, squeezed onto one line.
    """
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= _MAX_ERROR_CHARS else text[: _MAX_ERROR_CHARS - 3] + "..."


def per_connection_factory(policy: Any) -> Callable[[], Any]:
    """The factory a served ``policy`` gives each connection: ``policy.for_connection`` when it has
    one (per-client state, e.g. a replay cursor), else the shared ``policy`` itself."""
    fork = getattr(policy, "for_connection", None)
    if callable(fork):
        return fork
    return lambda: policy


def _decode_request(message: str | bytes) -> dict[str, Any]:
    if isinstance(message, str):
        raise RequestError("expected a binary msgpack frame, got a text frame")
    try:
        obs = msgpack_numpy.unpackb(message)
    except Exception as exc:  # msgpack's own errors, and numpy's for a bad array payload
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise RequestError(f"request is not a valid msgpack frame ({detail})") from None
    if not isinstance(obs, dict):
        raise RequestError(f"request must be a msgpack map (the observation dict), got {type(obs).__name__}")
    return obs


def _reply_dict(result: Any) -> dict[str, Any]:
    if isinstance(result, ActionChunk):
        return {"actions": result.actions}
    if isinstance(result, dict):
        return dict(result)
    raise TypeError(f"policy.infer must return an ActionChunk or a dict, got {type(result).__name__}")


class PolicyServer:
    """Serve ``policy`` over openpi's websocket protocol.

    Background use (tests, one-machine runs)::

        with PolicyServer(policy, port=0) as server:   # port 0: a free port, see server.port
            client = OpenPIClient(port=server.port)

    Foreground use (``compliantvla serve``): ``PolicyServer(policy, host="0.0.0.0").serve_forever()``.

    Per connection: ``policy_factory()`` when given, else ``policy.for_connection()`` when ``policy``
    has it, else ``policy`` itself (shared); see the module docstring.

    Args:
        policy: an object with ``infer(dict) -> ActionChunk | dict``; may be None with ``policy_factory``.
        host: interface to bind.
        port: TCP port; 0 picks a free one (read it from ``.port`` after ``start``).
        api_key: when set, clients must send ``Authorization: Api-Key <key>``.
        metadata: the first frame every client receives; default ``{"policy_name": policy.name}``.
        max_frame_bytes: largest request frame accepted (``None``: unlimited, like openpi).
        policy_factory: called once per connection for that connection's own policy.
    """

    def __init__(
        self,
        policy: Any = None,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
        metadata: dict[str, Any] | None = None,
        *,
        max_frame_bytes: int | None = DEFAULT_MAX_FRAME_BYTES,
        policy_factory: Callable[[], Any] | None = None,
    ) -> None:
        if policy is None and policy_factory is None:
            raise ValueError("PolicyServer needs a policy or a policy_factory")
        if policy is None:
            policy = policy_factory()  # one instance up front: its name for the metadata
        self.policy = policy
        self._policy_factory = policy_factory or per_connection_factory(policy)
        self.host = host
        self.port = int(port)
        self.api_key = api_key
        if metadata is None:
            metadata = {"policy_name": str(getattr(policy, "name", type(policy).__name__))}
        self.metadata = dict(metadata)
        self.max_frame_bytes = max_frame_bytes
        self._metadata_frame = msgpack_numpy.packb(self.metadata)
        self._infer_lock = threading.Lock()
        self._server: Any = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """``ws://host:port`` (the bound port once started)."""
        return f"ws://{self.host}:{self.port}"

    # -- lifecycle ----------------------------------------------------------------------------

    def _bind(self) -> None:
        if self._server is not None:
            raise RuntimeError(f"policy server already running at {self.url}")
        from websockets.sync.server import serve

        self._server = serve(
            self._handle,
            self.host,
            self.port,
            compression=None,
            max_size=self.max_frame_bytes,
            process_request=self._process_request,
        )
        self.port = int(self._server.socket.getsockname()[1])
        logger.info("policy server %s listening on %s", self.metadata.get("policy_name", ""), self.url)

    def start(self) -> PolicyServer:
        """Bind and serve in a background (daemon) thread; returns self."""
        self._bind()
        self._thread = threading.Thread(
            target=self._server.serve_forever, name=f"PolicyServer:{self.port}", daemon=True
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Bind and serve in this thread until ``stop()`` (from another thread) or Ctrl-C."""
        self._bind()
        try:
            self._server.serve_forever()
        except KeyboardInterrupt:
            logger.info("policy server interrupted")
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop accepting, close open connections (code 1001) and wait for handlers. Idempotent."""
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=10.0)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- protocol -----------------------------------------------------------------------------

    def _process_request(self, connection: Any, request: Any) -> Any:
        """Health check and API key check, before the websocket handshake completes."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            expected = f"Api-Key {self.api_key}".encode()
            given = (request.headers.get("Authorization") or "").encode()
            if not hmac.compare_digest(given, expected):
                logger.warning(
                    "refused connection from %s: wrong or missing API key", connection.remote_address
                )
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "wrong or missing API key\n")
        return None

    def _handle(self, connection: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = connection.remote_address  # unavailable once the socket is closed
        logger.info("connection from %s opened", peer)
        try:
            try:
                policy = self._policy_factory()  # this connection's own (see the module docstring)
            except Exception as exc:
                logger.exception("policy for the connection from %s could not be built", peer)
                self._fail(connection, exc)
                return
            connection.send(self._metadata_frame)
            prev_total_s: float | None = None
            while True:
                message = connection.recv()
                start_s = time.monotonic()
                try:
                    obs = _decode_request(message)
                    infer_start_s = time.monotonic()
                    with self._infer_lock:
                        result = policy.infer(obs)
                    infer_s = time.monotonic() - infer_start_s
                    reply = _reply_dict(result)
                    timing = {"infer_ms": infer_s * 1000.0}
                    if prev_total_s is not None:
                        # as openpi: the previous request's total, which includes its send time
                        timing["prev_total_ms"] = prev_total_s * 1000.0
                    reply["server_timing"] = timing
                    frame = msgpack_numpy.packb(reply)
                except RequestError as exc:  # the client's fault: one log line, no traceback
                    logger.warning("bad request from %s: %s", peer, exc)
                    self._fail(connection, exc)
                    return
                except Exception as exc:  # the policy's (or its reply's): the operator wants the traceback
                    logger.exception("policy server request from %s failed", peer)
                    self._fail(connection, exc)
                    return
                connection.send(frame)
                prev_total_s = time.monotonic() - start_s
        except ConnectionClosed:
            logger.info("connection from %s closed", peer)

    @staticmethod
    def _fail(connection: Any, exc: BaseException) -> None:
        """openpi's error answer (a text frame, then close 1011), with one line instead of a traceback."""
        connection.send(error_line(exc))
        connection.close(code=_CLOSE_INTERNAL_ERROR, reason=_ERROR_CLOSE_REASON)
