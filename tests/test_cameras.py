"""The robot path's cameras (``robots/cameras.py``) against real sources.

- ``OpenCVCamera`` plays a real video file written here with ``cv2.VideoWriter`` (MJPG in AVI, 30
  fps, 640x480, the frame index coded in the picture's red level): the rate, the latest-frame
  semantics (a reader gets the newest frame, never a queue, and never waits), the timestamps, the
  crop/pad to 224x224 RGB, and the end of the file (a one-line error, the last frame kept and
  reported stale, no hang).
- ``RealSenseCamera`` plays a real librealsense recording made here with librealsense's own
  ``software_device`` + ``recorder`` (librealsense 2.59 writes rosbag2 ``.db3``; it refuses a
  ``.bag`` name, checked below), through ``rs.config.enable_device_from_file``.
- The specs, and the CLI's one-line errors for cameras.

The simulated camera (robot-sim renders, ``cameras.SimCamera`` reads) runs in
``tests/test_franka_hil.py``, in an HIL episode with the 1 kHz loop.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from compliantvla.robots.cameras import (  # noqa: E402
    IMAGE_SIZE_PX,
    CameraError,
    FrameAgeLog,
    OpenCVCamera,
    RealSenseCamera,
    SimCamera,
    fit_image,
    parse_camera_spec,
)

FPS = 30.0
N_FRAMES = 45  # 1.5 s
W, H = 640, 480
STRIP_PX = 80  # blue strips left and right: outside the centred 480x480 square


def _level(i: int) -> int:
    return 30 + 4 * i  # the red level coding frame i (30 .. 206)


def _picture_bgr(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 2] = _level(i)  # red (OpenCV is BGR)
    img[:, :STRIP_PX] = (255, 0, 0)  # blue strips
    img[:, W - STRIP_PX :] = (255, 0, 0)
    return img


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cams") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert writer.isOpened()
    for i in range(N_FRAMES):
        writer.write(_picture_bgr(i))
    writer.release()
    return path


def _index(image_rgb: np.ndarray) -> int:
    """The frame index from the red level at the picture's centre."""
    red = float(image_rgb[100:124, 100:124, 0].mean())
    return round((red - 30) / 4)


def test_fit_image_crops_or_pads_to_the_square():
    rgb = _picture_bgr(10)[..., ::-1]
    crop = fit_image(rgb, IMAGE_SIZE_PX, "crop")
    assert crop.shape == (224, 224, 3) and crop.dtype == np.uint8
    # the centred 480x480 square only: no blue strip survives, red everywhere
    assert crop[..., 2].max() < 10 and abs(float(crop[..., 0].mean()) - _level(10)) < 2
    pad = fit_image(rgb, IMAGE_SIZE_PX, "pad")
    assert pad.shape == (224, 224, 3)
    bar = (224 - round(480 * 224 / 640)) // 2  # 28 black rows top and bottom
    assert pad[: bar - 1].max() == 0 and pad[-(bar - 1) :].max() == 0
    assert pad[112, 2, 2] > 200 and pad[112, 112, 0] == pytest.approx(_level(10), abs=2)
    with pytest.raises(ValueError, match="fit"):
        fit_image(rgb, 224, "stretch")


def test_opencv_camera_plays_a_video_file_at_its_rate_with_latest_frame_semantics(video):
    cam = OpenCVCamera("overview", str(video)).start()
    try:
        assert cam.rate_hz == pytest.approx(FPS)  # the file's own rate
        first = cam.wait_first_frame(5.0)
        assert first.image.shape == (224, 224, 3) and first.image.dtype == np.uint8
        assert not first.image.flags.writeable  # published frames are immutable
        assert _index(first.image) == first.seq - 1
        time.sleep(0.6)
        # readers never wait: 1000 reads take well under a frame period
        t0 = time.perf_counter()
        for _ in range(1000):
            frame = cam.latest()
        assert (time.perf_counter() - t0) < 0.01
        assert frame is not None
        # the newest frame, not the next one in a queue: ~18 frames were published by now
        assert frame.seq >= 10 and _index(frame.image) == frame.seq - 1
        assert frame.age_s() < 0.2  # fresh: at most a period or two old
        # timestamps: monotonic capture time near now, wall time consistent with it, the file's clock
        assert abs((time.time() - frame.capture_wall_s) - frame.age_s()) < 0.01
        assert frame.device_time_s == pytest.approx(frame.seq / FPS, abs=1.5 / FPS)
        later = None
        deadline = time.monotonic() + 1.0
        while later is None or later.seq == frame.seq:
            later = cam.latest()
            assert time.monotonic() < deadline
            time.sleep(0.002)
        assert later.capture_monotonic_s > frame.capture_monotonic_s
        # the end of the file: the thread ends with one line, the last frame stays and goes stale
        deadline = time.monotonic() + 5.0
        while cam.alive:
            assert time.monotonic() < deadline, "the camera thread did not end at the file's end"
            time.sleep(0.01)
        assert cam.error is not None and "\n" not in cam.error
        assert cam.error == f"opencv:{video}: the stream ended after {N_FRAMES} frames"
        last = cam.latest()
        assert last is not None and last.seq == N_FRAMES and _index(last.image) == N_FRAMES - 1
        stats = cam.stats()
        assert stats["frames"] == N_FRAMES
        assert stats["rate_hz"] == pytest.approx(FPS, rel=0.15)
        assert stats["interval_ms"]["p50"] == pytest.approx(1e3 / FPS, rel=0.15)
        time.sleep(cam.stale_after_s)
        ages = FrameAgeLog()
        ages.add(last.age_s(), cam.stale_after_s)
        assert ages.summary()["stale_reads"] == 1
    finally:
        t0 = time.perf_counter()
        cam.close()
        assert time.perf_counter() - t0 < 1.0


def test_opencv_camera_that_cannot_open_is_one_line(tmp_path):
    with pytest.raises(CameraError, match="cannot open video file") as err:
        OpenCVCamera("wrist", str(tmp_path / "missing.avi")).start()
    assert "\n" not in str(err.value)
    t0 = time.monotonic()
    with pytest.raises(CameraError, match=r"cannot open camera opencv:97"):
        OpenCVCamera("wrist", 97).start()  # no such device: fails at once, no hang
    assert time.monotonic() - t0 < 10.0


# --- RealSense: a recording made by librealsense itself ---------------------------------------------

RS_FRAMES = 30


@pytest.fixture(scope="module")
def rs():
    return pytest.importorskip("pyrealsense2")


def _record(rs, path: Path, frames: int = RS_FRAMES) -> None:
    """A colour stream of ``frames`` 640x480 rgb8 frames at 30 Hz, red level coding the index,
    recorded by librealsense's recorder from a software device (no camera needed)."""
    dev = rs.software_device()
    sensor = dev.add_sensor("Color")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, 600.0, 600.0, 320.0, 240.0
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.color, 0, 0, W, H, 30, 3
    vs.fmt, vs.intrinsics = rs.format.rgb8, intr
    profile = sensor.add_video_stream(vs)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(10)
    sensor.open(profile)
    sensor.start(queue)
    t0 = time.monotonic()
    for i in range(frames):
        # the recorder keeps each frame's arrival time, which real-time playback follows: 30 Hz
        time.sleep(max(0.0, t0 + i / 30.0 - time.monotonic()))
        img = np.ascontiguousarray(_picture_bgr(i)[..., ::-1])
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride = img, 3, W * 3
        f.timestamp, f.domain, f.frame_number = i * 1000.0 / 30, rs.timestamp_domain.hardware_clock, i
        f.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(f)
        queue.wait_for_frame(1000)
    sensor.stop()
    sensor.close()
    del recorder  # the recording is written when the recorder goes


def test_librealsense_259_records_rosbag2_not_bag(rs, tmp_path):
    """Why the recordings here are ``.db3``: librealsense 2.59's recorder refuses a ``.bag`` name."""
    with pytest.raises(RuntimeError, match=r"Output file must have \.db3 extension"):
        rs.recorder(str(tmp_path / "x.bag"), rs.software_device())


def test_realsense_camera_plays_a_librealsense_recording(rs, tmp_path):
    path = tmp_path / "wrist.db3"
    _record(rs, path)
    assert path.stat().st_size > 0
    cam = parse_camera_spec("wrist", f"realsense:{path}")
    assert isinstance(cam, RealSenseCamera) and cam.path == str(path)
    cam.start()
    try:
        assert cam.rate_hz == 30.0  # the recording's stream rate
        first = cam.wait_first_frame(5.0)
        assert first.image.shape == (224, 224, 3) and first.image.dtype == np.uint8
        # RGB as recorded, the centred square: red coded, no blue strip
        assert first.image[..., 2].max() < 10
        seen = [(first.seq, _index(first.image), first.device_time_s)]
        deadline = time.monotonic() + 10.0
        while cam.alive:
            f = cam.latest()
            if f is not None and f.seq != seen[-1][0]:
                seen.append((f.seq, _index(f.image), f.device_time_s))
            assert time.monotonic() < deadline, "playback did not end"
            time.sleep(0.005)
        # played in real time (librealsense may drop a frame under load): indices and the device's
        # clock increase together, 1/30 s per recorded frame
        idx = np.array([s[1] for s in seen])
        dev_t = np.array([s[2] for s in seen])
        assert np.all(np.diff(idx) > 0) and idx[-1] >= RS_FRAMES - 3
        np.testing.assert_allclose(dev_t - dev_t[0], (idx - idx[0]) / 30.0, atol=2e-3)
        stats = cam.stats()
        assert stats["frames"] >= RS_FRAMES * 0.6
        assert 15.0 < stats["rate_hz"] < 40.0
        # the end of the recording: one line, the last frame kept
        assert cam.error is not None and "the stream ended after" in cam.error and "\n" not in cam.error
        assert cam.latest() is not None
    finally:
        cam.close()


def test_realsense_camera_that_is_absent_is_one_line(rs, tmp_path):
    with pytest.raises(FileNotFoundError):
        RealSenseCamera("wrist", path=str(tmp_path / "none.db3")).start()
    t0 = time.monotonic()
    with pytest.raises(CameraError, match=r"no RealSense 000000000000 found \(none connected\)") as err:
        RealSenseCamera("wrist", serial="000000000000").start()  # no such device on this machine
    assert "\n" not in str(err.value) and time.monotonic() - t0 < 2.0


# --- specs and the CLI --------------------------------------------------------------------------------


def test_camera_specs():
    assert parse_camera_spec("wrist", "none") is None
    cam = parse_camera_spec("wrist", "opencv:2@15")
    assert isinstance(cam, OpenCVCamera) and cam.source == 2 and cam.rate_hz == 15.0
    cam = parse_camera_spec("overview", "opencv:/data/clip.mp4")
    assert isinstance(cam, OpenCVCamera) and cam.source == "/data/clip.mp4"
    cam = parse_camera_spec("wrist", "realsense:123456789")
    assert isinstance(cam, RealSenseCamera) and cam.serial == "123456789" and cam.path is None
    cam = parse_camera_spec("wrist", "realsense")
    assert isinstance(cam, RealSenseCamera) and cam.serial is None and cam.rate_hz == 30.0
    cam = parse_camera_spec("wrist", "sim@5", robot_ip="127.0.0.1")
    assert isinstance(cam, SimCamera) and cam.rate_hz == 5.0 and cam.stale_after_s == pytest.approx(0.6)
    for bad in ("webcam", "opencv", "sim:3", "opencv:0@fast", "opencv:0@0"):
        with pytest.raises(ValueError, match="--wrist-camera"):
            parse_camera_spec("wrist", bad, robot_ip="127.0.0.1")


def _cli(*args: str, pre: str = "") -> subprocess.CompletedProcess:
    code = f"import sys; {pre}from compliantvla.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


def test_cli_camera_errors_are_one_line(tmp_path):
    base = ("run", "--robot", "franka", "--robot-ip", "127.0.251.250", "--task", "R2", "--out", str(tmp_path))
    r = _cli(*base, "--wrist-camera", "webcam")
    assert r.returncode == 2 and "--wrist-camera 'webcam': expected none, sim" in r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    r = _cli(*base, "--policy", "openpi")  # a VLA needs images: refused before connecting
    assert r.returncode == 2 and "--policy openpi needs camera images" in r.stderr
    assert r.stderr.count("\n") == 1
    # without pyrealsense2 (made unimportable in that process): what to install, one line, exit 1
    r = _cli(*base, "--wrist-camera", "realsense", pre="sys.modules['pyrealsense2'] = None; ")
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "a RealSense camera needs pyrealsense2: pip install 'compliantvla[cameras]'" in r.stderr
