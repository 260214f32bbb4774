"""A client for openpi policy servers (Pi0/Pi0.5 via ``scripts/serve_policy.py``, or ``compliantvla serve``).

The openpi websocket protocol, as openpi's ``WebsocketPolicyServer`` / ``WebsocketClientPolicy``
speak it:

1. The client opens ``ws://host:port`` (no compression); an optional API key travels as the
   header ``Authorization: Api-Key <key>``.
2. The server's first frame is the policy metadata (a msgpack map, possibly empty).
3. Per request the client sends one binary msgpack frame (the observation dict) and the server
   answers one binary frame: a map with ``"actions"`` (horizon, action_dim) plus extras such as
   ``"server_timing"``/``"policy_timing"`` (milliseconds).
4. A text frame instead of a reply is a server-side error (openpi sends the traceback), after which
   the server closes the connection.

Arrays travel in :mod:`compliantvla.policies.msgpack_numpy` (openpi's wire format). This module
needs ``websockets`` and ``msgpack`` and never imports ``openpi_client``.

Failure behaviour: every problem surfaces as :class:`PolicyError` with a message that says what
happened. After a dropped connection, a timeout or a server error the connection is discarded;
the next :meth:`OpenPIClient.infer` or :meth:`OpenPIClient.reset` reconnects (with the same
bounded retries as the first connect).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np

from compliantvla.formats import ActionChunk, Observation, PolicyError, validate_actions
from compliantvla.policies import msgpack_numpy

logger = logging.getLogger(__name__)

# openpi's LIBERO example (examples/libero/main.py): images resized (with padding) to 224x224,
# 8-dim state, replan every 5 env steps.
LIBERO_IMAGE_SIZE_PX = 224
LIBERO_STATE_DIM = 8
LIBERO_REPLAN_STEPS = 5

DEFAULT_MAX_FRAME_BYTES = 64 * 1024 * 1024

# websocket close code 1009: "message too big"
_CLOSE_MESSAGE_TOO_BIG = 1009


# --- observation adapter -------------------------------------------------------------------------


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Float images in [0, 1] -> uint8 (as openpi's image_tools.convert_to_uint8); uint8 unchanged.

    uint8 keeps the request small (two 224x224x3 images are 300 kB) and is what openpi's
    LiberoInputs expects.
    """
    if np.issubdtype(image.dtype, np.floating):
        return (255.0 * np.clip(image, 0.0, 1.0)).astype(np.uint8)
    return image.astype(np.uint8, copy=False)


def resize_with_pad(image: np.ndarray, height_px: int, width_px: int) -> np.ndarray:
    """Resize an HxWxC uint8 image to ``height_px`` x ``width_px`` keeping its aspect ratio.

    Behaves like openpi's ``image_tools.resize_with_pad`` (itself a copy of
    ``tf.image.resize_with_pad``): scale by the limiting side with PIL bilinear, then centre the
    result on a black canvas. Square inputs (LIBERO renders 256x256) get a plain bilinear resize.
    """
    if image.shape[:2] == (height_px, width_px):
        return image
    from PIL import Image  # pillow is a core dependency; imported here to keep import time low

    pil = Image.fromarray(image)
    cur_w, cur_h = pil.size
    ratio = max(cur_w / width_px, cur_h / height_px)
    new_h, new_w = int(cur_h / ratio), int(cur_w / ratio)
    resized = pil.resize((new_w, new_h), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (width_px, height_px), 0)
    canvas.paste(resized, (max(0, (width_px - new_w) // 2), max(0, (height_px - new_h) // 2)))
    return np.asarray(canvas)


def _prepare_image(image: np.ndarray, size_px: int, rotate_180: bool) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 image, got shape {image.shape}")
    if rotate_180:
        image = image[::-1, ::-1]
    return np.ascontiguousarray(resize_with_pad(_to_uint8(np.ascontiguousarray(image)), size_px, size_px))


def libero_obs_to_openpi(
    obs: Observation,
    *,
    image_size_px: int = LIBERO_IMAGE_SIZE_PX,
    rotate_180: bool = False,
    prompt: str | None = None,
) -> dict[str, Any]:
    """Build the observation dict openpi's LIBERO policies (``pi0_libero``, ``pi05_libero``) expect.

    Keys and contents, as in openpi's ``examples/libero/main.py`` and ``LiberoInputs``:

    - ``"observation/image"``: the overview (agent-view) camera, ``obs.images["overview"]``.
    - ``"observation/wrist_image"``: the wrist (eye-in-hand) camera, ``obs.images["wrist"]``.
    - ``"observation/state"``: ``obs.state``, 8 floats: TCP position [m] (3), TCP orientation as
      an axis-angle vector [rad] (3), the two gripper finger positions [m] (2). This is exactly
      robosuite's ``robot0_eef_pos``, ``quat2axisangle(robot0_eef_quat)``, ``robot0_gripper_qpos``
      concatenation the LIBERO training data was recorded with; the model's normalisation
      statistics are per index, so the order matters.
    - ``"prompt"``: the task instruction (``prompt`` overrides ``obs.instruction``).

    Images are HxWx3; float images in [0, 1] are converted to uint8.

    Why no rotation by default: ``Observation`` images are upright on every backend. robosuite/LIBERO
    renders come out upside down (OpenGL origin bottom-left) and openpi's LIBERO training data was
    stored rotated by 180 degrees, i.e. upright; openpi's example flips both raw renders
    (``img[::-1, ::-1]``) before sending, and ``envs/libero.py`` applies that same flip, so its
    images go as they are. ``rotate_180=True`` is for images that break the ``Observation``
    contract (raw robosuite renders from outside our envs).

    Why 224 px: Pi0's SigLIP image encoder takes 224x224; openpi's example renders LIBERO at
    256x256 (the training resolution) and resizes with padding on the client, which keeps the
    request small and the resize identical to training. The rotation happens before the resize,
    as in openpi's example.
    """
    missing = [name for name in ("overview", "wrist") if name not in obs.images]
    if missing:
        raise ValueError(
            f"openpi LIBERO policies need images {missing} in Observation.images (have "
            f"{sorted(obs.images)}); observe the env with images=True"
        )
    state = np.asarray(obs.state, dtype=np.float64).reshape(-1)
    if state.shape != (LIBERO_STATE_DIM,):
        raise ValueError(
            f"LIBERO state must have {LIBERO_STATE_DIM} entries (pos 3, axis-angle 3, fingers 2), "
            f"got shape {np.shape(obs.state)}"
        )
    return {
        "observation/image": _prepare_image(obs.images["overview"], image_size_px, rotate_180),
        "observation/wrist_image": _prepare_image(obs.images["wrist"], image_size_px, rotate_180),
        "observation/state": state,
        "prompt": str(obs.instruction if prompt is None else prompt),
    }


# --- client --------------------------------------------------------------------------------------


@functools.cache
def _legacy_connect_kwargs() -> dict[str, Any]:
    """websockets >= 17 deprecates calling ``connect()`` outside ``with`` unless ``legacy=True``.

    We hold one connection across many calls, so we opt into the direct-connection behaviour
    where the flag exists (older releases have no flag and behave that way by default).
    """
    from websockets.sync.client import connect

    return {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


def _format_uri(host: str, port: int | None) -> str:
    uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
    return uri if port is None else f"{uri}:{port}"


def _close_codes(exc: BaseException) -> set[int]:
    """The close codes of a websockets ConnectionClosed, sent and received."""
    frames = (getattr(exc, "sent", None), getattr(exc, "rcvd", None))
    return {int(frame.code) for frame in frames if frame is not None}


class OpenPIClient:
    """A :class:`~compliantvla.policies.base.Policy` backed by an openpi websocket policy server.

    Connects in the constructor and reads the server's metadata (``.metadata``). ``infer`` accepts
    an :class:`Observation` (converted by ``obs_adapter``, LIBERO layout by default, images sent
    upright as the Observation holds them: what the CLI sends too) or a raw dict that is sent as
    is, and returns the server's full chunk (``pi0_libero``: 50 rows, ``pi05_libero``: 10 rows; the
    caller executes the first ``replan_steps``).

    Args:
        host: host name, or a full ``ws://``/``wss://`` URI.
        port: TCP port (openpi's ``serve_policy.py`` default is 8000); ``None`` if in ``host``.
        api_key: sent as ``Authorization: Api-Key <key>`` when set.
        name: the policy's name in results.
        obs_adapter: ``Observation -> dict``; ``None`` accepts raw dicts only.
        connect_tries: connection attempts before giving up (>= 1).
        connect_backoff_s: wait after the first failed attempt; doubles after each further one.
        connect_backoff_max_s: cap on one wait.
        open_timeout_s: limit on one TCP + websocket handshake + metadata frame.
        recv_timeout_s: limit on waiting for one reply (``None``: wait forever). The first query of
            a freshly started openpi server includes JIT compilation and can take tens of seconds.
        max_frame_bytes: largest frame accepted from or sent to the server (``None``: unlimited,
            like openpi's own client).
        connect: connect in the constructor; ``False`` defers it to the first ``reset``/``infer``
            (so an evaluation worker can build the client from plain config and report a server
            that is not up as an episode error).
    """

    # a network policy: the chunk executor prefetches its chunks in a background thread
    is_local: ClassVar[bool] = False

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        *,
        api_key: str | None = None,
        name: str = "openpi",
        obs_adapter: Callable[[Observation], dict[str, Any]] | None = libero_obs_to_openpi,
        connect_tries: int = 10,
        connect_backoff_s: float = 0.5,
        connect_backoff_max_s: float = 8.0,
        open_timeout_s: float = 10.0,
        recv_timeout_s: float | None = 120.0,
        max_frame_bytes: int | None = DEFAULT_MAX_FRAME_BYTES,
        connect: bool = True,
    ) -> None:
        if connect_tries < 1:
            raise ValueError(f"connect_tries must be >= 1, got {connect_tries}")
        self.name = name
        self.uri = _format_uri(host, port)
        self.obs_adapter = obs_adapter
        # the episode loop renders the cameras for us when an adapter builds image observations
        self.needs_images = obs_adapter is not None
        self.connect_tries = int(connect_tries)
        self.connect_backoff_s = float(connect_backoff_s)
        self.connect_backoff_max_s = float(connect_backoff_max_s)
        self.open_timeout_s = float(open_timeout_s)
        self.recv_timeout_s = recv_timeout_s
        self.max_frame_bytes = max_frame_bytes
        self._api_key = api_key
        self._lock = threading.Lock()
        self._ws: Any = None
        self.metadata: dict[str, Any] = {}
        self.seed: int | None = None
        if connect:
            self._connect()

    # -- connection ---------------------------------------------------------------------------

    def _connect(self) -> None:
        """Open the connection and read the metadata frame, retrying with exponential backoff."""
        from websockets.exceptions import InvalidStatus, InvalidURI, WebSocketException
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self._api_key}"} if self._api_key else None
        last_error: BaseException | None = None
        for attempt in range(self.connect_tries):
            if attempt > 0:
                time.sleep(min(self.connect_backoff_s * 2 ** (attempt - 1), self.connect_backoff_max_s))
            try:
                ws = connect(
                    self.uri,
                    additional_headers=headers,
                    compression=None,
                    max_size=self.max_frame_bytes,
                    open_timeout=self.open_timeout_s,
                    **_legacy_connect_kwargs(),
                )
            except InvalidURI as exc:
                raise PolicyError(f"invalid policy server address {self.uri!r}: {exc}") from exc
            except InvalidStatus as exc:
                status = exc.response.status_code
                if status in (401, 403):
                    raise PolicyError(
                        f"policy server at {self.uri} rejected the connection (HTTP {status}): "
                        "wrong or missing API key"
                    ) from exc
                last_error = exc  # e.g. 503 while the server is shutting down or starting
                continue
            except (OSError, TimeoutError, WebSocketException) as exc:
                last_error = exc
                logger.debug("policy server %s not reachable (try %d): %s", self.uri, attempt + 1, exc)
                continue
            try:
                first = ws.recv(timeout=self.open_timeout_s)
            except Exception as exc:
                ws.close()
                last_error = exc
                continue
            if isinstance(first, str):
                ws.close()
                raise PolicyError(f"policy server at {self.uri} sent an error instead of metadata:\n{first}")
            try:
                metadata = msgpack_numpy.unpackb(first)
            except Exception as exc:
                ws.close()
                raise PolicyError(f"policy server at {self.uri} sent unreadable metadata: {exc}") from exc
            self._ws = ws
            self.metadata = metadata if isinstance(metadata, dict) else {"metadata": metadata}
            logger.info("connected to policy server %s", self.uri)
            return
        raise PolicyError(
            f"no policy server at {self.uri} after {self.connect_tries} tries (last error: {last_error!r})"
        )

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):  # already broken; nothing more to do
                ws.close()

    @property
    def connected(self) -> bool:
        """Whether a connection is open (it may still turn out dead on the next call)."""
        return self._ws is not None

    def close(self) -> None:
        """Close the connection. A later ``infer``/``reset`` reconnects."""
        with self._lock:
            self._drop()

    def __enter__(self) -> OpenPIClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Policy protocol ----------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """Start an episode: reconnect if the connection was lost.

        openpi servers keep no per-episode state and take no seed (the server samples its own
        noise), so the seed is only recorded in ``.seed``.
        """
        self.seed = int(seed)
        with self._lock:
            if self._ws is None:
                self._connect()

    def infer(self, obs: Observation | Mapping[str, Any]) -> ActionChunk:
        """Send one observation, return the server's action chunk.

        ``latency_s`` is the round trip: encode, send, server inference, receive, decode.
        ``info`` holds the reply's other entries (``server_timing``, ``policy_timing``, ...).
        """
        if isinstance(obs, Mapping):
            request = dict(obs)
        elif isinstance(obs, Observation):
            if self.obs_adapter is None:
                raise TypeError("OpenPIClient has no obs_adapter; pass a dict observation")
            request = self.obs_adapter(obs)
        else:
            raise TypeError(f"obs must be an Observation or a dict, got {type(obs).__name__}")
        response, latency_s = self.exchange(request)
        if "actions" not in response:
            raise PolicyError(f"reply from {self.uri} has no 'actions' (got {sorted(response)})")
        actions = validate_actions(response["actions"])
        info = {key: value for key, value in response.items() if key != "actions"}
        return ActionChunk(actions=actions, latency_s=latency_s, info=info)

    def exchange(self, request: Mapping[str, Any]) -> tuple[dict[str, Any], float]:
        """Send one request dict, return (the server's reply dict, round-trip latency [s]).

        The reply is not checked beyond being a map; adapters whose servers answer something
        other than (H, 7) actions (``policies.rdt``) build on this.
        """
        from websockets.exceptions import ConnectionClosed

        with self._lock:
            if self._ws is None:
                self._connect()
            start_s = time.perf_counter()
            try:
                frame = msgpack_numpy.packb(dict(request))
            except (TypeError, ValueError) as exc:
                raise PolicyError(f"cannot encode observation for {self.uri}: {exc}") from exc
            if self.max_frame_bytes is not None and len(frame) > self.max_frame_bytes:
                raise PolicyError(
                    f"observation frame of {len(frame)} bytes exceeds max_frame_bytes={self.max_frame_bytes}"
                )
            try:
                self._ws.send(frame)
                reply = self._ws.recv(timeout=self.recv_timeout_s)
            except TimeoutError as exc:
                # A late reply would be mistaken for the next request's answer: drop the connection.
                self._drop()
                raise PolicyError(
                    f"no reply from policy server {self.uri} within {self.recv_timeout_s} s"
                ) from exc
            except ConnectionClosed as exc:
                self._drop()
                if _CLOSE_MESSAGE_TOO_BIG in _close_codes(exc):
                    raise PolicyError(
                        f"frame too big for the connection to {self.uri} (websocket close 1009; our "
                        f"max_frame_bytes={self.max_frame_bytes}): {exc}"
                    ) from exc
                raise PolicyError(f"connection to policy server {self.uri} lost: {exc}") from exc
            except OSError as exc:
                self._drop()
                raise PolicyError(f"connection to policy server {self.uri} lost: {exc}") from exc

            if isinstance(reply, str):
                # openpi's server sends the traceback as a text frame, then closes.
                self._drop()
                raise PolicyError(f"error in policy server {self.uri}:\n{reply}")
            try:
                response = msgpack_numpy.unpackb(reply)
            except Exception as exc:
                raise PolicyError(f"unreadable reply from policy server {self.uri}: {exc}") from exc
            latency_s = time.perf_counter() - start_s

        if not isinstance(response, dict):
            raise PolicyError(f"reply from {self.uri} has no 'actions' (got {type(response).__name__})")
        return response, latency_s
