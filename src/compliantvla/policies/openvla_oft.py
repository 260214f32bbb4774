"""A client for OpenVLA-OFT's deployment server (``vla-scripts/deploy.py`` in moojink/openvla-oft).

The server, as ``deploy.py`` defines it (FastAPI + uvicorn, default port 8777, binds 0.0.0.0):

- ``POST /act`` with a JSON body whose arrays are json-numpy encoded (the server calls
  ``json_numpy.patch()``; our codec: :mod:`compliantvla.policies.json_numpy`). The body is the
  observation dict plus ``"instruction"``; ``get_vla_action`` reads ``"full_image"`` (the third-person
  camera), every key containing ``"wrist"`` as an extra camera (LIBERO: ``"wrist_image"``), and
  ``"state"`` (the proprio vector, normalised server-side with the checkpoint's statistics).
- A body ``{"encoded": "<json-numpy text>"}`` is the "double-encoded" form for clients without
  json-numpy; the reply is then a JSON string holding json-numpy text. We send the plain form and
  accept both reply forms.
- The reply is a JSON list of ``NUM_ACTIONS_CHUNK`` actions (LIBERO: 8 rows of 7), each a
  json-numpy array, un-normalised with the checkpoint's ``unnorm_key`` statistics.
- On any exception the server logs the traceback and answers the JSON string ``"error"`` with
  HTTP 200 (so a status check alone does not catch it). FastAPI answers 422 when the body is not a
  JSON object.
- There is no health endpoint and no authentication; FastAPI serves ``/openapi.json``.

The LIBERO mapping, as OpenVLA-OFT's ``experiments/robot/libero/run_libero_eval.py``:

- images: OFT's eval rotates robosuite's upside-down renders by 180 degrees (``img[::-1, ::-1]``,
  "to match train preprocessing", as in openpi), which makes them upright: exactly what
  ``Observation`` images already are (``envs/libero.py`` applies the same flip), so they are sent
  as they are (``rotate_180=True`` only for raw robosuite renders), uint8 HxWx3. OFT's client then
  resizes to 224x224 with its training pipeline (JPEG encode/decode + lanczos3 in TensorFlow); the
  server applies exactly that resize to any image not already 224x224, so we send the images at
  their native size rather than approximate the TensorFlow resize with PIL (256x256 LIBERO
  renders: ~0.5 MB per request as base64).
- ``"state"``: 8 floats, TCP position [m], TCP axis-angle [rad], 2 finger positions [m]: the same
  layout as ``Observation.state``.
- actions: columns 0-5 are the LIBERO delta action (same scaling as ours: robosuite OSC_POSE, 1.0 =
  5 cm / 0.5 rad). The gripper column comes out in [0, 1] with 0 = close, 1 = open (OpenVLA's RLDS
  loader flips the sign); ``process_action`` maps it to [-1, 1], binarises it with ``np.sign`` and
  inverts it. We do the same: ``gripper = -sign(2 g - 1)`` (-1 open .. +1 closed).
- OFT executes all 8 rows open-loop (``num_open_loop_steps = 8``): run it with ``replan_steps``
  8 (or fewer, with the chunk executor's look-ahead).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np

from compliantvla.formats import ActionChunk, Observation, PolicyError, validate_actions
from compliantvla.policies import json_numpy

logger = logging.getLogger(__name__)

OFT_DEFAULT_PORT = 8777
OFT_LIBERO_CHUNK = 8
DEFAULT_MAX_BODY_BYTES = 64 * 1024 * 1024


def libero_obs_to_oft(obs: Observation, *, rotate_180: bool = False) -> dict[str, Any]:
    """The request body OpenVLA-OFT's LIBERO checkpoints expect (without ``"instruction"``).

    See the module docstring for why the upright images are neither rotated nor resized
    (``rotate_180=True``: for raw robosuite renders, which are upside down).
    """
    missing = [name for name in ("overview", "wrist") if name not in obs.images]
    if missing:
        raise ValueError(
            f"OpenVLA-OFT LIBERO policies need images {missing} in Observation.images (have "
            f"{sorted(obs.images)}); observe the env with images=True"
        )

    def prepare(image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 image, got shape {image.shape}")
        if np.issubdtype(image.dtype, np.floating):
            image = (255.0 * np.clip(image, 0.0, 1.0)).astype(np.uint8)
        if rotate_180:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image, dtype=np.uint8)

    state = np.asarray(obs.state, dtype=np.float64).reshape(-1)
    if state.shape != (8,):
        raise ValueError(
            f"LIBERO state must have 8 entries (pos 3, axis-angle 3, fingers 2), got {state.shape}"
        )
    return {
        "full_image": prepare(obs.images["overview"]),
        "wrist_image": prepare(obs.images["wrist"]),
        "state": state,
    }


def oft_actions_to_ours(actions: Any) -> np.ndarray:
    """OFT LIBERO reply rows -> our action layout: gripper [0 close, 1 open] -> -sign(2 g - 1).

    Raises PolicyError for a wrong shape or non-finite values (before the gripper mapping, so a
    NaN gripper is reported, not turned into 0).
    """
    arr = validate_actions(actions).copy()
    arr[:, 6] = -np.sign(2.0 * arr[:, 6] - 1.0)
    return arr


class OpenVLAOFTClient:
    """A :class:`~compliantvla.policies.base.Policy` backed by an OpenVLA-OFT ``deploy.py`` server.

    Args:
        host: host name or ``http://host:port`` URL.
        port: TCP port (``deploy.py`` default 8777).
        name: the policy's name in results.
        obs_adapter: ``Observation -> dict`` (LIBERO layout by default); ``"instruction"`` is added.
        connect: probe the server in the constructor (else at the first ``reset``/``infer``).
        connect_tries: attempts of the readiness probe (a TCP connect) before giving up.
        connect_backoff_s, connect_backoff_max_s: wait after the first failed probe, doubling, capped.
        timeout_s: limit on one request (connect + inference + reply).
        max_body_bytes: largest request or reply body accepted.
        convert_gripper: map OFT's [0, 1] gripper to ours (``oft_actions_to_ours``); ``False`` for
            checkpoints already trained on -1 open .. +1 close.
    """

    is_local: ClassVar[bool] = False

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = OFT_DEFAULT_PORT,
        *,
        name: str = "openvla-oft",
        obs_adapter: Callable[[Observation], dict[str, Any]] = libero_obs_to_oft,
        connect: bool = True,
        connect_tries: int = 10,
        connect_backoff_s: float = 0.5,
        connect_backoff_max_s: float = 8.0,
        timeout_s: float = 60.0,
        max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
        convert_gripper: bool = True,
    ) -> None:
        if connect_tries < 1:
            raise ValueError(f"connect_tries must be >= 1, got {connect_tries}")
        base = host if host.startswith(("http://", "https://")) else f"http://{host}"
        if port is not None:
            base = f"{base}:{port}"
        self.url = base.rstrip("/") + "/act"
        parsed = urllib.parse.urlsplit(self.url)
        self._address = (
            parsed.hostname or "127.0.0.1",
            parsed.port or (443 if parsed.scheme == "https" else 80),
        )
        self.name = name
        self.obs_adapter = obs_adapter
        self.needs_images = True  # the episode loop renders the cameras for us
        self.connect_tries = int(connect_tries)
        self.connect_backoff_s = float(connect_backoff_s)
        self.connect_backoff_max_s = float(connect_backoff_max_s)
        self.timeout_s = float(timeout_s)
        self.max_body_bytes = int(max_body_bytes)
        self.convert_gripper = convert_gripper
        self.metadata: dict[str, Any] = {"server": "openvla-oft deploy.py", "url": self.url}
        self.seed: int | None = None
        self._ready = False
        if connect:
            self.wait_until_up()

    def wait_until_up(self) -> None:
        """Probe the server with TCP connects, retrying with exponential backoff; PolicyError if down."""
        last_error: BaseException | None = None
        for attempt in range(self.connect_tries):
            if attempt > 0:
                time.sleep(min(self.connect_backoff_s * 2 ** (attempt - 1), self.connect_backoff_max_s))
            try:
                with socket.create_connection(self._address, timeout=min(self.timeout_s, 5.0)):
                    self._ready = True
                    return
            except OSError as exc:
                last_error = exc
        raise PolicyError(
            f"no OpenVLA-OFT server at {self.url} after {self.connect_tries} tries "
            f"(last error: {last_error!r})"
        )

    def reset(self, seed: int) -> None:
        """Start an episode (the server keeps no episode state; the seed is only recorded)."""
        self.seed = int(seed)
        if not self._ready:
            self.wait_until_up()

    def close(self) -> None:
        """Nothing to close: every request is its own HTTP connection."""

    def infer(self, obs: Observation | Mapping[str, Any]) -> ActionChunk:
        """POST one observation to ``/act``; returns the chunk in our action layout."""
        if isinstance(obs, Mapping):
            body_obj = dict(obs)
        elif isinstance(obs, Observation):
            body_obj = self.obs_adapter(obs)
            body_obj["instruction"] = str(obs.instruction)
        else:
            raise TypeError(f"obs must be an Observation or a dict, got {type(obs).__name__}")
        if not self._ready:
            self.wait_until_up()
        try:
            body = json_numpy.dumps(body_obj).encode()
        except (TypeError, ValueError) as exc:
            raise PolicyError(f"cannot encode observation for {self.url}: {exc}") from exc
        if len(body) > self.max_body_bytes:
            raise PolicyError(
                f"request body of {len(body)} bytes exceeds max_body_bytes={self.max_body_bytes}"
            )
        request = urllib.request.Request(
            self.url, data=body, method="POST", headers={"Content-Type": "application/json"}
        )
        start_s = time.perf_counter()
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                raw = response.read(self.max_body_bytes + 1)
        except urllib.error.HTTPError as exc:
            detail = b""
            with contextlib.suppress(Exception):  # the body is only for the message
                detail = exc.read(2000)
            raise PolicyError(
                f"OpenVLA-OFT server {self.url} answered HTTP {exc.code}: {detail.decode(errors='replace')}"
            ) from exc
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            if isinstance(reason, TimeoutError | socket.timeout):
                raise PolicyError(
                    f"no reply from OpenVLA-OFT server {self.url} within {self.timeout_s} s"
                ) from exc
            raise PolicyError(f"connection to OpenVLA-OFT server {self.url} failed: {reason}") from exc
        latency_s = time.perf_counter() - start_s
        if len(raw) > self.max_body_bytes:
            raise PolicyError(f"reply from {self.url} exceeds max_body_bytes={self.max_body_bytes}")
        actions = self._parse_reply(raw)
        if self.convert_gripper:
            actions = oft_actions_to_ours(actions)
        return ActionChunk(actions=actions, latency_s=latency_s, info={"server": "openvla-oft"})

    def _parse_reply(self, raw: bytes) -> np.ndarray:
        try:
            reply = json_numpy.loads(raw)
            if isinstance(reply, str) and reply != "error":
                reply = json_numpy.loads(reply)  # the double-encoded form
        except (ValueError, TypeError) as exc:
            raise PolicyError(f"unreadable reply from OpenVLA-OFT server {self.url}: {exc}") from exc
        if isinstance(reply, str):
            raise PolicyError(
                f"OpenVLA-OFT server {self.url} answered 'error' (its log has the traceback; check the "
                "observation keys full_image/wrist_image/state/instruction and the unnorm_key)"
            )
        if not isinstance(reply, list) or not reply:
            raise PolicyError(f"reply from {self.url} is not a list of actions: {type(reply).__name__}")
        try:
            stacked = np.stack([np.asarray(row, dtype=np.float64).reshape(-1) for row in reply])
        except (ValueError, TypeError) as exc:
            raise PolicyError(f"reply from {self.url} has rows of different lengths: {exc}") from exc
        return validate_actions(stacked)
