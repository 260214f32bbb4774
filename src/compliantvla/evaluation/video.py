"""Episode videos (``--record video``): one mp4 per episode, both cameras side by side, a force overlay.

Each env step gives one frame: the wrist camera left, the overview camera right (224 x 224 each on
the MuJoCo tasks), and a band below them with the episode time, the coach's phase, the largest
per-axis force |F_i| (the quantity the 30 N rule judges) as text and as a bar with the limit marked,
|F| and the applied stiffness K = (kx, ky, kz). The video plays at the env step rate (20 fps on
the MuJoCo tasks), so episode time is video time.

OpenCV (``opencv-python``, the ``video`` extra; LIBERO needs it anyway) encodes it with its bundled
FFmpeg as MPEG-4 Part 2 (``mp4v``): no system codec is needed, and every player and
``cv2.VideoCapture`` reads it. The file is written under a temporary name and renamed when the
episode ends, so a killed run never leaves a half-written ``.mp4`` behind.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from compliantvla.evaluation.protocol import FrameInfo

__all__ = ["BAND_HEIGHT_PX", "EpisodeVideo", "VideoUnavailableError", "require_cv2"]

BAND_HEIGHT_PX = 56  # the overlay band under the cameras: two text lines and the force bar
BAR_FULL_SCALE = 1.5  # the force bar's right end, in force limits (the limit sits at 2/3 of it)
_BG = (32, 32, 32)  # BGR
_TEXT = (235, 235, 235)
_OK, _NEAR, _OVER = (80, 180, 80), (40, 160, 240), (60, 60, 230)  # green, orange, red (BGR)


class VideoUnavailableError(RuntimeError):
    """OpenCV is not installed (``--record video`` needs the ``video`` extra)."""


def require_cv2() -> ModuleType:
    """The ``cv2`` module, or ``VideoUnavailableError`` saying how to install it."""
    try:
        import cv2
    except ImportError as err:
        raise VideoUnavailableError(
            f"--record video needs OpenCV ({err}): pip install -e '.[video]' (opencv-python<5)"
        ) from None
    return cv2


class EpisodeVideo:
    """An mp4 being written, one frame per ``add_frame`` (``protocol.FrameSink``).

    ``path``: the final file; ``fps``: frames per second (the env step rate); ``force_limit_n``:
    the limit the bar marks; ``title``: the first overlay line's prefix (task, stage, seed).
    ``close()`` finishes the file and returns the number of frames (0: no file is left).
    """

    def __init__(
        self, path: str | os.PathLike[str], fps: float, force_limit_n: float, title: str = ""
    ) -> None:
        self.cv2 = require_cv2()
        self.path = Path(path)
        # the container is picked from the suffix: the temporary name must end in .mp4 too
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp.mp4")
        self.fps = float(fps)
        self.force_limit_n = float(force_limit_n)
        self.title = title
        self.frames = 0
        self._writer = None
        self._size: tuple[int, int] | None = None  # (width, height) of the first frame

    def add_frame(self, images: dict[str, np.ndarray], info: FrameInfo) -> None:
        """Append one frame: ``images`` holds RGB uint8 ``wrist`` and ``overview`` (same height)."""
        frame = self.compose(images, info)
        if self._writer is None:
            self._size = (frame.shape[1], frame.shape[0])
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = self.cv2.VideoWriter(
                str(self._tmp), self.cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self._size
            )
            if not self._writer.isOpened():
                raise VideoUnavailableError(f"OpenCV cannot write {self._tmp} (mp4v)")
        self._writer.write(frame)
        self.frames += 1

    def compose(self, images: dict[str, np.ndarray], info: FrameInfo) -> np.ndarray:
        """One BGR frame: the cameras side by side over the overlay band (even width and height,
        as the encoder wants)."""
        cv2 = self.cv2
        cams = [np.asarray(images[k], dtype=np.uint8) for k in ("wrist", "overview") if k in images]
        h0 = cams[0].shape[0]
        # cameras of different heights (a backend's own sizes) are scaled to the first one's height
        cams = [
            c if c.shape[0] == h0 else cv2.resize(c, (round(c.shape[1] * h0 / c.shape[0]), h0)) for c in cams
        ]
        top = np.concatenate(cams, axis=1)[:, :, ::-1]  # RGB -> BGR
        w = top.shape[1]
        band = np.empty((BAND_HEIGHT_PX, w, 3), np.uint8)
        band[:] = _BG
        time_s, phase, hold = info.time_s, info.phase, info.hold
        f = np.asarray(info.wrench_n, dtype=np.float64)[:3]
        f_axis = float(np.max(np.abs(f))) if np.all(np.isfinite(f)) else float("nan")
        f_norm = float(np.linalg.norm(f))
        k = np.asarray(info.stiffness_n_per_m, dtype=np.float64)
        font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.42
        line1 = f"{self.title}  t {time_s:5.2f} s  {phase or '-'}{'  HOLD' if hold else ''}"
        k_text = "/".join(f"{v:.0f}" for v in k)
        line2 = f"max|Fi| {f_axis:5.1f} N  |F| {f_norm:5.1f} N  K {k_text} N/m"
        cv2.putText(band, line1, (6, 16), font, scale, _TEXT, 1, cv2.LINE_AA)
        cv2.putText(band, line2, (6, 34), font, scale, _TEXT, 1, cv2.LINE_AA)
        # the force bar: max |F_i| against the limit (a white tick); red past it
        x0, x1, y0, y1 = 6, w - 6, 42, 52
        cv2.rectangle(band, (x0, y0), (x1, y1), (90, 90, 90), 1)
        full_n = BAR_FULL_SCALE * self.force_limit_n
        if np.isfinite(f_axis):
            frac = min(f_axis / full_n, 1.0)
            limit_n = self.force_limit_n
            color = _OVER if f_axis > limit_n else _NEAR if f_axis > 2 / 3 * limit_n else _OK
            cv2.rectangle(band, (x0 + 1, y0 + 1), (x0 + 1 + round(frac * (x1 - x0 - 2)), y1 - 1), color, -1)
        x_lim = x0 + round((x1 - x0) / BAR_FULL_SCALE)
        cv2.line(band, (x_lim, y0 - 2), (x_lim, y1 + 2), (255, 255, 255), 1)
        frame = np.concatenate([top, band], axis=0)
        return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]

    def close(self) -> int:
        """Finish the file (renamed into place); returns the frame count (0: nothing written)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            if self.frames:
                os.replace(self._tmp, self.path)
        self._tmp.unlink(missing_ok=True)
        return self.frames

    def abort(self) -> None:
        """Drop the file being written (the episode failed before the video could end)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        self._tmp.unlink(missing_ok=True)
