"""Cameras for the robot path: each camera in its own thread at camera rate, the latest frame for readers.

A ``Camera`` opens its source in the caller's thread (so a missing device is a one-line error before
any motion), then grabs frames in a thread of its own at the source's rate, converts each to what
the policies expect (``IMAGE_SIZE_PX`` x ``IMAGE_SIZE_PX`` RGB uint8, upright: the size of our MuJoCo
scenes' renders and of openpi's LIBERO input, ``envs/mujoco/scene.py``, ``policies/openpi.py``) and
publishes it as an immutable ``Frame`` by a reference swap. Readers (the env side: policy
observations, the coach's input) take ``latest()``: one attribute read, no lock, no copy, no wait;
a frame is never written after it was published (each frame is a new array), so a reader may keep
it. Each frame carries its capture time on the monotonic clock (``time.monotonic()``, one clock for
all processes of the machine) and the wall clock, so a reader can tell its age (``Frame.age_s``)
and report stale frames. Nothing here runs in, or waits for, the 1 kHz loop.

Sources (``parse_camera_spec``; the CLI's ``--wrist-camera`` / ``--overview-camera``):

==========================  ========================================================================
``none``                    no camera (``render()`` leaves the key out)
``realsense[:SERIAL]``      an Intel RealSense colour stream via ``pyrealsense2`` (640x480 at 30 Hz)
``realsense:FILE.db3``      a RealSense recording played back in real time (librealsense 2.59 writes
                            rosbag2 ``.db3``; older ``.bag`` recordings play too)
``opencv:INDEX``            a USB (UVC) camera via OpenCV's ``cv2.VideoCapture(INDEX)``
``opencv:PATH``             a video file, played at its own frame rate (tests, replays)
``sim``                     the simulated camera of ``compliantvla robot-sim`` (``robots/sim_cameras.py``)
==========================  ========================================================================

Any spec takes ``@HZ`` (e.g. ``sim@15``, ``opencv:0@30``): the rate to ask the source for.
The image is fitted to the square by ``fit``: ``crop`` (default: the centred square of the picture,
scaled; no black bars, like our square renders) or ``pad`` (the whole picture scaled into the square
on black, like openpi's ``resize_with_pad``).

A source that ends (a file's end, an unplugged device, a robot-sim that stopped) ends the thread
with ``error`` set to one line; ``latest()`` keeps returning the last frame, whose age grows.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from compliantvla.robots import sim_cameras

IMAGE_SIZE_PX = 224  # envs/mujoco/scene.py IMAGE_SIZE_PX; policies/openpi.py LIBERO_IMAGE_SIZE_PX
CAMERA_NAMES = ("wrist", "overview")
FITS = ("crop", "pad")
DEFAULT_RATE_HZ = {"realsense": 30.0, "opencv": 30.0, "sim": 10.0}
FIRST_FRAME_TIMEOUT_S = 5.0
NO_FRAME_TIMEOUT_S = 1.0  # a device that sends nothing for this long counts as gone
_INTERVALS = 4096  # capture intervals kept for the rate statistics


class CameraError(ConnectionError):
    """A camera could not be opened or stopped delivering; the message is one line."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One published frame. ``image`` is never written again once published (read-only)."""

    image: np.ndarray  # (IMAGE_SIZE_PX, IMAGE_SIZE_PX, 3) uint8 RGB, upright
    seq: int  # 1, 2, ...: frames this camera published
    capture_monotonic_s: float  # time.monotonic() at capture (system-wide clock)
    capture_wall_s: float  # time.time() at capture
    device_time_s: float | None  # the source's own clock (RealSense timestamp, file position, sim time)

    def age_s(self, now_monotonic_s: float | None = None) -> float:
        """Seconds since capture."""
        now = time.monotonic() if now_monotonic_s is None else now_monotonic_s
        return now - self.capture_monotonic_s


def fit_image(image_rgb: np.ndarray, size_px: int = IMAGE_SIZE_PX, fit: str = "crop") -> np.ndarray:
    """An HxWx3 uint8 image as ``size_px`` x ``size_px`` (a new array): ``crop`` takes the centred
    square and scales it (area interpolation when shrinking), ``pad`` scales the whole picture into
    the square and centres it on black (openpi's ``resize_with_pad`` layout)."""
    import cv2

    if fit not in FITS:
        raise ValueError(f"fit must be one of {', '.join(FITS)}, got {fit!r}")
    h, w = image_rgb.shape[:2]
    if fit == "crop":
        side = min(h, w)
        y0, x0 = (h - side) // 2, (w - side) // 2
        square = image_rgb[y0 : y0 + side, x0 : x0 + side]
        if side == size_px:
            return np.array(square)
        interp = cv2.INTER_AREA if side > size_px else cv2.INTER_LINEAR
        return cv2.resize(square, (size_px, size_px), interpolation=interp)
    ratio = max(w, h) / size_px
    new_w, new_h = max(1, int(w / ratio)), max(1, int(h / ratio))
    interp = cv2.INTER_AREA if ratio > 1 else cv2.INTER_LINEAR
    scaled = cv2.resize(image_rgb, (new_w, new_h), interpolation=interp)
    out = np.zeros((size_px, size_px, 3), dtype=np.uint8)
    y0, x0 = (size_px - new_h) // 2, (size_px - new_w) // 2
    out[y0 : y0 + new_h, x0 : x0 + new_w] = scaled
    return out


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _percentiles_ms(values_s: np.ndarray) -> dict[str, float]:
    """p50/p99/max of ``values_s`` (non-empty) in ms."""
    ms = values_s * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


class Camera:
    """A frame source in its own thread; subclasses implement ``_open``, ``_grab`` and ``_release``.

    ``start()`` opens the source here and starts the thread; ``latest()`` is the newest frame (None
    before the first); ``error`` is why the thread ended (None while it runs or after ``close``).
    """

    kind: ClassVar[str] = "camera"
    paced: ClassVar[bool] = False  # True: the thread sleeps to rate_hz (a source that never blocks)

    def __init__(
        self,
        name: str,
        rate_hz: float | None = None,
        size_px: int = IMAGE_SIZE_PX,
        fit: str = "crop",
        stale_after_s: float | None = None,
    ) -> None:
        if fit not in FITS:
            raise ValueError(f"camera fit must be one of {', '.join(FITS)}, got {fit!r}")
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"camera rate must be > 0 Hz, got {rate_hz}")
        self.name = name
        self.rate_hz = rate_hz if rate_hz is not None else DEFAULT_RATE_HZ.get(self.kind, 30.0)
        self.size_px = size_px
        self.fit = fit
        self._stale_after_s = stale_after_s
        self.error: str | None = None
        self.frames = 0
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._intervals_s = np.zeros(_INTERVALS)
        self._first_capture_s = math.nan
        self._last_capture_s = math.nan

    @property
    def stale_after_s(self) -> float:
        """A frame older than this counts as stale when read: as given, or three periods of the
        rate (which a file or recording may set on opening), at least 0.2 s."""
        if self._stale_after_s is not None:
            return self._stale_after_s
        return max(0.2, 3.0 / self.rate_hz)

    # --- subclass interface -----------------------------------------------------------------

    def describe(self) -> str:
        """The source, as the user named it (for messages and records)."""
        return self.kind

    def check_available(self) -> None:
        """Raise ImportError (one line, what to install) when this kind's library is missing."""

    def _open(self) -> None:
        """Open the source (caller's thread); raise CameraError (one line) when it cannot be."""

    def _grab(self) -> tuple[np.ndarray, float | None, float | None] | None:  # pragma: no cover
        """The next picture (HxWx3 uint8 RGB), the source's time [s] or None, the capture time on
        the monotonic clock or None (now); None when the stream ended. Camera thread only."""
        raise NotImplementedError

    def _release(self) -> None:
        """Release the source (camera thread, when it ends)."""

    # --- public API -------------------------------------------------------------------------

    def start(self) -> Camera:
        """Open the source and start the camera thread; returns self."""
        self._open()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        return self

    def latest(self) -> Frame | None:
        """The newest frame (None before the first); never blocks."""
        return self._latest

    @property
    def alive(self) -> bool:
        """Whether the camera thread still delivers."""
        return self._thread is not None and not self._done.is_set()

    def wait_first_frame(self, timeout_s: float = FIRST_FRAME_TIMEOUT_S) -> Frame:
        """Block (env side, before an episode) until the first frame; CameraError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            frame = self._latest
            if frame is not None:
                return frame
            if self.error is not None:
                raise CameraError(f"{self.name} camera: {self.error}")
            if self._done.is_set() or time.monotonic() > deadline:
                raise CameraError(f"{self.name} camera ({self.describe()}): no frame within {timeout_s:g} s")
            time.sleep(0.005)

    def stats(self) -> dict[str, Any]:
        """Frames, the measured rate [Hz] and capture interval p50/p99/max [ms], the error."""
        n = min(max(self.frames - 1, 0), _INTERVALS)
        span = self._last_capture_s - self._first_capture_s
        out: dict[str, Any] = {
            "source": self.describe(),
            "frames": self.frames,
            "rate_hz": (self.frames - 1) / span if self.frames > 1 and span > 0 else None,
            "requested_rate_hz": self.rate_hz,
            "error": self.error,
        }
        if n:
            out["interval_ms"] = _percentiles_ms(self._intervals_s[:n])
        return out

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (it releases the source); returns within about ``timeout_s``."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    # --- the camera thread ------------------------------------------------------------------

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = time.monotonic()
        try:
            while not self._stop.is_set():
                got = self._grab()
                if got is None:
                    self.error = f"{self.describe()}: the stream ended after {self.frames} frames"
                    break
                image, device_s, capture_s = got
                if capture_s is None:
                    capture_s = time.monotonic()
                wall_s = time.time() - (time.monotonic() - capture_s)
                self._publish(image, device_s, capture_s, wall_s)
                if self.paced:
                    next_s += period_s
                    wait_s = next_s - time.monotonic()
                    if wait_s > 0:
                        self._stop.wait(wait_s)
                    else:
                        next_s = time.monotonic()  # behind: no burst to catch up
        except CameraError as err:
            self.error = _one_line(err)
        except Exception as err:  # a driver failure ends this camera, never the process
            self.error = _one_line(f"{self.describe()}: {type(err).__name__}: {err}")
        finally:
            try:
                self._release()
            except Exception as err:  # releasing a gone device may fail too; keep the first error
                self.error = self.error or _one_line(f"{self.describe()}: release failed: {err}")
            self._done.set()

    def _publish(self, image: np.ndarray, device_s: float | None, capture_s: float, wall_s: float) -> None:
        if image.shape[:2] != (self.size_px, self.size_px) or self.fit == "pad":
            img = fit_image(image, self.size_px, self.fit)
        else:
            img = np.array(image)  # a copy of our own: the source may reuse its buffer
        img.setflags(write=False)
        if self.frames:
            self._intervals_s[(self.frames - 1) % _INTERVALS] = capture_s - self._last_capture_s
        else:
            self._first_capture_s = capture_s
        self._last_capture_s = capture_s
        self.frames += 1
        self._latest = Frame(img, self.frames, capture_s, wall_s, device_s)  # the reference swap


class OpenCVCamera(Camera):
    """A USB (UVC) camera by index, or a video file by path, through ``cv2.VideoCapture``.

    A device delivers at its own rate (``read`` blocks until the next frame; the driver's buffer is
    set to one frame so ``read`` returns the newest, not a queued one); a file is played at its
    frame rate (``CAP_PROP_FPS``, or ``rate_hz`` when given). OpenCV's BGR is converted to RGB.
    """

    kind = "opencv"

    def __init__(self, name: str, source: int | str, **kwargs: Any) -> None:
        self.source = source
        self.is_file = isinstance(source, str)
        self._file_rate_given = kwargs.get("rate_hz") is not None
        super().__init__(name, **kwargs)
        self._cap: Any = None

    @property
    def paced(self) -> bool:  # type: ignore[override]
        return self.is_file

    def describe(self) -> str:
        return f"opencv:{self.source}"

    def _open(self) -> None:
        import cv2

        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            what = "video file" if self.is_file else "camera"
            raise CameraError(f"{self.name} camera: cannot open {what} {self.describe()}")
        if self.is_file:
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if not self._file_rate_given and fps > 0:
                self.rate_hz = fps
        else:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            cap.set(cv2.CAP_PROP_FPS, self.rate_hz)
        self._cap = cap

    def _grab(self) -> tuple[np.ndarray, float | None, float | None] | None:
        import cv2

        ok, bgr = self._cap.read()  # OpenCV releases the GIL while it waits and decodes
        if not ok:
            if self.is_file:
                return None
            raise CameraError(f"{self.describe()}: no frame (camera unplugged?) after {self.frames} frames")
        capture_s = time.monotonic()
        pos_ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), pos_ms / 1e3, capture_s

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def _import_realsense() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        hint = (
            " (it needs the system library libusb-1.0: apt-get install libusb-1.0-0)"
            if "libusb" in str(err)
            else ""
        )
        raise ImportError(
            f"a RealSense camera needs pyrealsense2: pip install 'compliantvla[cameras]'{hint}",
            name="pyrealsense2",
        ) from err
    return rs


class RealSenseCamera(Camera):
    """An Intel RealSense colour stream through ``pyrealsense2`` (librealsense's pipeline), from a
    device (``serial`` or the first one found) or a recording played back in real time (``path``:
    ``.db3``, the rosbag2 files librealsense 2.59 records, or an older ``.bag``).

    ``wait_for_frames`` releases the GIL while it waits. The device's own timestamp is kept as
    ``device_time_s``; the capture time is the frame's arrival in this process.
    """

    kind = "realsense"

    def __init__(
        self,
        name: str,
        serial: str | None = None,
        path: str | None = None,
        width_px: int = 640,
        height_px: int = 480,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.serial, self.path = serial, path
        self.width_px, self.height_px = width_px, height_px
        self._pipe: Any = None
        self._playback: Any = None

    def describe(self) -> str:
        return f"realsense:{self.path or self.serial}" if (self.path or self.serial) else "realsense"

    def check_available(self) -> None:
        _import_realsense()

    def _open(self) -> None:
        rs = self._rs = _import_realsense()
        cfg = rs.config()
        if self.path is not None:
            import os

            if not os.path.isfile(self.path):
                raise FileNotFoundError(2, "No such file or directory", self.path)
            cfg.enable_device_from_file(self.path, repeat_playback=False)
            cfg.enable_stream(rs.stream.color)
        else:  # look first: pipeline.start waits 15 s for a device that is not there
            found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            if not found or (self.serial and self.serial not in found):
                which = f"RealSense {self.serial}" if self.serial else "RealSense"
                have = f" (connected: {', '.join(found)})" if found else " (none connected)"
                raise CameraError(f"{self.name} camera: no {which} found{have}")
            if self.serial:
                cfg.enable_device(self.serial)
            fps = round(self.rate_hz)
            cfg.enable_stream(rs.stream.color, self.width_px, self.height_px, rs.format.rgb8, fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as err:
            which = f" {self.serial}" if self.serial else ""
            raise CameraError(
                f"{self.name} camera: cannot start RealSense{which} ({self.describe()}): {_one_line(err)}"
            ) from err
        self._pipe = pipe
        if self.path is not None:
            self._playback = profile.get_device().as_playback()
            self._playback.set_real_time(True)
            stream = profile.get_stream(rs.stream.color).as_video_stream_profile()
            if stream.fps() > 0:
                self.rate_hz = float(stream.fps())

    def _grab(self) -> tuple[np.ndarray, float | None, float | None] | None:
        rs = self._rs
        waited_s = 0.0
        while True:
            ok, frames = self._pipe.try_wait_for_frames(200)
            if ok:
                break
            if self._stop.is_set():
                return None
            if self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                return None  # the recording ended
            waited_s += 0.2
            if waited_s >= NO_FRAME_TIMEOUT_S:
                raise CameraError(
                    f"{self.describe()}: no frame for {waited_s:.1f} s (device unplugged?) "
                    f"after {self.frames} frames"
                )
        capture_s = time.monotonic()
        color = frames.get_color_frame()
        if not color:
            return self._grab()
        data = np.asanyarray(color.get_data())
        fmt = color.get_profile().format()
        if fmt == rs.format.bgr8:
            data = data[..., ::-1]
        elif fmt != rs.format.rgb8:
            raise CameraError(f"{self.describe()}: colour format {fmt} (expected rgb8 or bgr8)")
        return np.ascontiguousarray(data), color.get_timestamp() / 1e3, capture_s

    def _release(self) -> None:
        if self._pipe is not None:
            pipe, self._pipe = self._pipe, None
            pipe.stop()


class SimCamera(Camera):
    """The simulated camera of ``compliantvla robot-sim`` at ``robot_ip``: robot-sim renders its own
    scene (the arm as it simulates it, the task's objects) and serves the frames through shared
    memory (``robots/sim_cameras.py``); this thread takes each new one. The client's side of the
    path is the same as with a device: a camera thread, the latest frame, its capture time (the
    moment robot-sim took the scene's state)."""

    kind = "sim"

    def __init__(self, name: str, robot_ip: str, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.robot_ip = robot_ip
        self._block: Any = None
        self._seq = 0

    def describe(self) -> str:
        return f"sim ({self.robot_ip})"

    def _open(self) -> None:
        if self.name not in sim_cameras.SIM_CAMERAS:
            raise ValueError(f"robot-sim renders {', '.join(sim_cameras.SIM_CAMERAS)}, not {self.name!r}")
        try:
            self._block = sim_cameras.FrameBlock(self.robot_ip)
        except FileNotFoundError as err:
            raise CameraError(
                f"{self.name} camera: no simulated cameras on {self.robot_ip} (start `compliantvla "
                f"robot-sim --hostname {self.robot_ip}` first)"
            ) from err
        self._index = sim_cameras.SIM_CAMERAS.index(self.name)
        self._block.request(self._index, self.rate_hz)

    def _grab(self) -> tuple[np.ndarray, float | None, float | None] | None:
        block, i = self._block, self._index
        waited_s = 0.0
        poll_s = min(0.005, 0.25 / self.rate_hz)
        while True:
            block.request(i, self.rate_hz)  # the renderer renders what a client asked for lately
            if block.failed:
                raise CameraError(f"{self.describe()}: robot-sim failed to render (see its output)")
            got = block.read(i, self._seq)
            if got is not None:
                image, seq, capture_s, sim_time_s = got
                self._seq = seq
                return image, sim_time_s, capture_s
            if self._stop.is_set():
                return None
            self._stop.wait(poll_s)
            waited_s += poll_s
            gone = block.server_age_s() > sim_cameras.SERVER_GONE_S
            if gone and waited_s >= max(NO_FRAME_TIMEOUT_S, 10.0 / self.rate_hz):
                raise CameraError(
                    f"{self.describe()}: robot-sim stopped serving frames after {self.frames} frames"
                )

    def _release(self) -> None:
        if self._block is not None:
            self._block.close()
            self._block = None


def parse_camera_spec(name: str, spec: str, robot_ip: str | None = None, fit: str = "crop") -> Camera | None:
    """The camera ``spec`` names (see the module docstring), not started; None for ``none``.
    A malformed spec is a ValueError (one line)."""
    text = spec.strip()
    rate_hz: float | None = None
    if "@" in text:
        text, _, rate = text.rpartition("@")
        try:
            rate_hz = float(rate)
        except ValueError:
            rate_hz = -1.0
        if not rate_hz > 0:
            raise ValueError(f"--{name}-camera {spec!r}: the rate after @ must be a number of Hz > 0")
    kind, _, arg = text.partition(":")
    kind = kind.lower()
    common: dict[str, Any] = {"rate_hz": rate_hz, "fit": fit}
    if kind == "none" and not arg:
        return None
    if kind == "sim" and not arg:
        if robot_ip is None:
            raise ValueError(f"--{name}-camera sim needs the robot-sim's address")
        return SimCamera(name, robot_ip, **common)
    if kind == "opencv" and arg:
        source: int | str = int(arg) if arg.isdigit() else arg
        return OpenCVCamera(name, source, **common)
    if kind == "realsense":
        if arg.lower().endswith((".db3", ".bag")):
            return RealSenseCamera(name, path=arg, **common)
        return RealSenseCamera(name, serial=arg or None, **common)
    raise ValueError(
        f"--{name}-camera {spec!r}: expected none, sim, realsense[:SERIAL|:FILE.db3], opencv:INDEX or "
        "opencv:PATH (each optionally @HZ)"
    )


class FrameAgeLog:
    """Frame ages seen by a reader (the env side), preallocated: ``add`` per read, ``summary`` per
    episode (p50/p99/max [ms], reads, stale reads: older than the camera's ``stale_after_s``)."""

    def __init__(self, capacity: int = 16384) -> None:
        self.ages_s = np.zeros(capacity)
        self.reads = 0
        self.stale = 0

    def add(self, age_s: float, stale_after_s: float) -> None:
        self.ages_s[self.reads % len(self.ages_s)] = age_s
        self.reads += 1
        if age_s > stale_after_s:
            self.stale += 1

    def reset(self) -> None:
        self.reads = self.stale = 0

    def summary(self) -> dict[str, Any]:
        n = min(self.reads, len(self.ages_s))
        out: dict[str, Any] = {"reads": self.reads, "stale_reads": self.stale}
        if n:
            out["age_ms"] = _percentiles_ms(self.ages_s[:n])
        return out


def open_cameras(specs: dict[str, str], robot_ip: str | None = None, fit: str = "crop") -> dict[str, Camera]:
    """Parse and start the cameras ``specs`` names (``{"wrist": "realsense", "overview": "none"}``);
    on a failure the ones already started are closed and the error raised."""
    cams = {name: parse_camera_spec(name, spec, robot_ip, fit) for name, spec in specs.items()}
    started: dict[str, Camera] = {}
    try:
        for name, cam in cams.items():
            if cam is not None:
                started[name] = cam.start()
    except BaseException:
        for cam in started.values():
            cam.close()
        raise
    return started
