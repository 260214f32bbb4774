"""Episodes in rerun (``--record rerun``, ``--viewer rerun``): an ``.rrd`` per episode, a live view.

One rerun recording per episode (application ``compliantvla``, recording name ``"<task> <stage>
seed <seed>"``), on one time line, ``sim_time`` (the episode's simulated time, a duration). Each env
step logs (``ENTITIES``; units in the names, the base frame for vectors):

- ``cameras/wrist``, ``cameras/overview``: both camera images (JPEG), where the env renders;
- ``wrench/force_n`` (Fx, Fy, Fz) and ``wrench/torque_nm``: the wrist wrench the 30 N rule judges;
- ``gains/stiffness_n_per_m`` (diag K as applied), ``gains/damping_ns_per_m`` (D),
  ``gains/alpha`` (the force-adaptive factor per axis);
- ``pose/ee_pos_m`` and ``pose/target_pos_m``: actual vs target TCP position as series, and in 3-D
  ``world/ee`` (the actual TCP pose, position and orientation, with axes) and ``world/target``;
- ``gripper``: the commanded gripper (-1 close .. 1 open);
- ``phase``: a text log entry whenever the coach's phase changes (``HOLD`` marks the zero-motion
  steps after the policy was lost).

The data come from ``run_episode``'s frame hook (``protocol.FrameSink``: camera images and the
step's trace row), so the live view follows the episode step by step. Frames come every
``--video-every`` env steps and only where the env renders; ``finish(trace)`` logs the steps that
had no frame from the finished trace, so an ``.rrd`` always holds every env step.

Sinks: a file (``--record rerun``: written under a temporary name, renamed when the episode ends)
and/or a viewer over gRPC (``--viewer rerun``: ``rr.spawn`` once per run, then every episode
connects; ``--viewer-url`` names a running viewer or ``rerun --serve-grpc`` instead).
rerun-sdk (the ``rerun`` extra) is imported only here, only when asked for.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np

if TYPE_CHECKING:
    from compliantvla.evaluation.protocol import FrameInfo

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_VIEWER_URL",
    "ENTITIES",
    "TIMELINE",
    "EpisodeRerun",
    "RerunUnavailableError",
    "RerunViewerError",
    "probe_viewer",
    "require_rerun",
    "spawn_viewer",
]

APPLICATION_ID = "compliantvla"
TIMELINE = "sim_time"  # the episode's simulated time [s], logged as a duration
DEFAULT_VIEWER_PORT = 9876  # rerun's own default
DEFAULT_VIEWER_URL = f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy"
JPEG_QUALITY = 85  # camera images: ~10 kB each instead of 150 kB raw (224 x 224 RGB)

# entity path -> (trace field, series names) of the per-step scalar series
SERIES: dict[str, tuple[str, tuple[str, ...]]] = {
    "wrench/force_n": ("wrench_n", ("Fx", "Fy", "Fz")),
    "wrench/torque_nm": ("wrench_n", ("Tx", "Ty", "Tz")),
    "gains/stiffness_n_per_m": ("stiffness_n_per_m", ("kx", "ky", "kz")),
    "gains/damping_ns_per_m": ("damping_ns_per_m", ("dx", "dy", "dz")),
    "gains/alpha": ("alpha", ("alpha_x", "alpha_y", "alpha_z")),
    "pose/ee_pos_m": ("ee_pos_m", ("x", "y", "z")),
    "pose/target_pos_m": ("target_pos_m", ("x_target", "y_target", "z_target")),
    "gripper": ("gripper", ("gripper",)),
}
CAMERAS = ("wrist", "overview")
ENTITIES: tuple[str, ...] = (
    *(f"cameras/{c}" for c in CAMERAS),
    *SERIES,
    "world/ee",
    "world/target",
    "phase",
)


class RerunUnavailableError(RuntimeError):
    """rerun-sdk is not installed (``--record rerun`` / ``--viewer rerun`` need the ``rerun`` extra)."""


def require_rerun(flag: str = "--record rerun") -> ModuleType:
    """The ``rerun`` module, or ``RerunUnavailableError`` saying how to install it."""
    try:
        import rerun
    except ImportError as err:
        raise RerunUnavailableError(
            f"{flag} needs rerun-sdk ({err}): pip install -e '.[rerun]' (rerun-sdk==0.41.0)"
        ) from None
    return rerun


class RerunViewerError(ConnectionError):
    """Nothing listens at the viewer URL (a one-line error, exit 1)."""


VIEWER_START_S = 10.0  # how long a spawned viewer may take to listen


def probe_viewer(url: str, timeout_s: float = 5.0) -> None:
    """Raise ``RerunViewerError`` unless something accepts a TCP connection at ``url``'s host and
    port (``rerun+http://HOST:PORT/proxy``; the port defaults to rerun's 9876)."""
    parts = urlsplit(url)
    if not parts.scheme.startswith("rerun") or not parts.hostname:
        raise ValueError(f"--viewer-url {url}: expected rerun+http://HOST:PORT/proxy")
    try:
        socket.create_connection(
            (parts.hostname, parts.port or DEFAULT_VIEWER_PORT), timeout=timeout_s
        ).close()
    except OSError as err:
        raise RerunViewerError(
            f"--viewer-url {url}: no rerun viewer listens there ({err.strerror or err}); start one "
            "(`rerun`, or headless `rerun --serve-web` / `rerun --serve-grpc`)"
        ) from None


def spawn_viewer(port: int = DEFAULT_VIEWER_PORT) -> str:
    """Start a rerun viewer listening on ``port`` (``rr.spawn``; an already running one is reused),
    wait until it listens and return the URL episodes connect to. Raises ``RerunUnavailableError``
    when it does not start (no viewer executable, no display)."""
    rr = require_rerun("--viewer rerun")
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    hint = (
        "; on a machine without a display run `rerun --serve-web` (or `--serve-grpc`) and pass --viewer-url"
    )
    try:
        # the viewer beside this Python (a virtual environment that is not activated), else PATH's
        beside = Path(sys.executable).with_name("rerun")
        rr.spawn(
            port=port,
            connect=False,
            hide_welcome_screen=True,
            executable_path=str(beside) if beside.exists() and not shutil.which("rerun") else None,
            # a stream of its own: spawn() is a no-op without an enabled recording (no rr.init here)
            recording=rr.RecordingStream(APPLICATION_ID),
        )
    except Exception as err:  # no viewer executable, or it would not start
        raise RerunUnavailableError(
            f"--viewer rerun: cannot start the rerun viewer ({type(err).__name__}: {str(err)[:160]}){hint}"
        ) from None
    deadline = time.monotonic() + VIEWER_START_S
    while True:
        try:
            probe_viewer(url, timeout_s=1.0)
            return url
        except RerunViewerError:
            if time.monotonic() > deadline:
                raise RerunUnavailableError(
                    f"--viewer rerun: the spawned rerun viewer is not listening on port {port} "
                    f"after {VIEWER_START_S:g} s{hint}"
                ) from None
            time.sleep(0.2)


def _series_values(field_name: str, entity: str, value: Any) -> list[float]:
    v = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if field_name == "wrench_n":
        v = v[3:6] if entity.endswith("torque_nm") else v[:3]
    return [float(x) for x in v]


class EpisodeRerun:
    """One episode's rerun recording (``protocol.FrameSink``): to ``path`` (an ``.rrd``), to a viewer
    at ``viewer_url``, or both.

    ``name``: the recording's name (``"<task> <stage> seed <seed>"``); ``force_limit_n`` is noted in
    the recording's ``episode`` text. ``add_frame`` logs one env step; ``finish(trace)`` logs the
    steps no frame came for, closes the sinks and renames the file into place (returns the number of
    env steps logged); ``abort()`` drops the file.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None,
        viewer_url: str | None = None,
        name: str = "",
        force_limit_n: float = 30.0,
        recording_id: str | None = None,
    ) -> None:
        if path is None and viewer_url is None:
            raise ValueError("EpisodeRerun needs a path, a viewer_url or both")
        self.rr = rr = require_rerun("--record rerun" if path is not None else "--viewer rerun")
        self.path = Path(path) if path is not None else None
        self._tmp = (
            self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp.rrd") if self.path is not None else None
        )
        self.name = name
        self.steps_logged = 0
        self._times_s: set[float] = set()  # sim times of the steps logged so far
        self._annotated_s: set[float] = set()  # sim times of the phase entries logged so far
        self._last_phase: str | None = None
        self._closed = False
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        sinks: list[Any] = []
        if self._tmp is not None:
            self._tmp.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self._tmp)))
        if viewer_url is not None:
            sinks.append(rr.GrpcSink(viewer_url))
        self.rec.set_sinks(*sinks)
        if name:
            self.rec.send_recording_name(name)
        self._log_static(force_limit_n)

    def _log_static(self, force_limit_n: float) -> None:
        rr, rec = self.rr, self.rec
        for entity, (_, names) in SERIES.items():
            rec.log(entity, rr.SeriesLines(names=list(names)), static=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/ee", rr.TransformAxes3D(axis_length=0.05), static=True)
        text = (
            f"{self.name}\n\nforce limit {force_limit_n:g} N per axis (|Fx|, |Fy|, |Fz|); "
            "K, D, alpha as applied; positions in the robot base frame [m]"
        )
        rec.log("episode", rr.TextDocument(text), static=True)

    def add_frame(self, images: dict[str, np.ndarray], info: FrameInfo) -> None:
        """Log one env step: its camera images and its trace row (``FrameInfo.row``; the overlay
        fields alone when the row is empty)."""
        row: Mapping[str, Any] = info.row or {
            "wrench_n": info.wrench_n,
            "stiffness_n_per_m": info.stiffness_n_per_m,
            "phase": info.phase,
            "hold": info.hold,
        }
        self._set_time(info.time_s)
        for cam in CAMERAS:
            img = images.get(cam)
            if img is not None:
                self.rec.log(
                    f"cameras/{cam}", self.rr.Image(np.asarray(img, np.uint8)).compress(JPEG_QUALITY)
                )
        self._log_row(info.time_s, row, annotate=True)

    def _set_time(self, time_s: float) -> None:
        self.rec.set_time(TIMELINE, duration=float(time_s))

    def _phase_text(self, row: Mapping[str, Any]) -> str:
        phase = str(row.get("phase", "") or "-")
        return f"{phase} HOLD" if bool(row.get("hold", False)) else phase

    def _log_row(self, time_s: float, row: Mapping[str, Any], annotate: bool) -> None:
        rr, rec = self.rr, self.rec
        for entity, (field_name, _) in SERIES.items():
            if field_name in row:
                rec.log(entity, rr.Scalars(_series_values(field_name, entity, row[field_name])))
        if "ee_pos_m" in row:
            rotvec = np.asarray(row.get("ee_rotvec_rad", np.zeros(3)), dtype=np.float64)
            angle = float(np.linalg.norm(rotvec))
            axis = rotvec / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
            rec.log(
                "world/ee",
                rr.Transform3D(
                    translation=np.asarray(row["ee_pos_m"], np.float64),
                    rotation_axis_angle=rr.RotationAxisAngle(axis=axis, radians=angle),
                ),
            )
        if "target_pos_m" in row:
            rec.log("world/target", rr.Points3D([np.asarray(row["target_pos_m"], np.float64)], radii=0.006))
        text = self._phase_text(row)
        if annotate and text != self._last_phase:
            rec.log("phase", rr.TextLog(text))
            self._annotated_s.add(float(time_s))
        if annotate:
            self._last_phase = text
        self._times_s.add(float(time_s))
        self.steps_logged += 1

    def finish(self, trace: Mapping[str, np.ndarray] | None = None) -> int:
        """Log the steps of ``trace`` no frame came for, close the sinks, rename the file into place;
        returns the env steps logged in all."""
        if self._closed:
            return self.steps_logged
        if trace is not None and len(trace.get("time_s", ())):
            self._log_missing(trace)
        self._close_sinks()
        if self._tmp is not None and self.path is not None:
            os.replace(self._tmp, self.path)
        return self.steps_logged

    def _log_missing(self, trace: Mapping[str, np.ndarray]) -> None:
        times = np.asarray(trace["time_s"], dtype=np.float64)
        fields = [k for k in trace if np.ndim(trace[k]) >= 1 and len(trace[k]) == len(times)]
        texts = []
        if "phase" in trace:
            hold = trace.get("hold", np.zeros(len(times), bool))
            texts = [
                self._phase_text({"phase": p, "hold": h}) for p, h in zip(trace["phase"], hold, strict=True)
            ]
        # phase segments: a segment no live entry annotated gets its entry at its first step
        starts = [i for i in range(len(texts)) if i == 0 or texts[i] != texts[i - 1]]
        annotate_at: set[int] = set()
        for j, start in enumerate(starts):
            end = starts[j + 1] if j + 1 < len(starts) else len(texts)
            if not any(float(t) in self._annotated_s for t in times[start:end]):
                annotate_at.add(start)
        for i, t in enumerate(times):
            if float(t) in self._times_s:
                continue
            self._set_time(float(t))
            self._log_row(float(t), {k: trace[k][i] for k in fields}, annotate=False)
            if i in annotate_at:
                self.rec.log("phase", self.rr.TextLog(texts[i]))

    def _close_sinks(self) -> None:
        self._closed = True
        with contextlib.suppress(RuntimeError):  # a viewer gone never costs the episode (the file is whole)
            self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()

    def abort(self) -> None:
        """Close the sinks and drop the file being written (the episode failed)."""
        if not self._closed:
            self._close_sinks()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
