"""One episode's frames to several recorders at once (``--record video,rerun``).

``run_episode`` sends each env step's camera images and ``FrameInfo`` to one ``FrameSink``
(``EpisodeRecording.video``); ``FanOut`` passes them on to every recorder it holds, in order.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from compliantvla.evaluation.protocol import FrameInfo, FrameSink

__all__ = ["FanOut", "fan_out"]


class FanOut:
    """A ``FrameSink`` that hands each frame to every sink of ``sinks``."""

    def __init__(self, sinks: Sequence[FrameSink]) -> None:
        self.sinks = list(sinks)

    def add_frame(self, images: dict[str, np.ndarray], info: FrameInfo) -> None:
        """Pass one env step's images and info to each sink."""
        for sink in self.sinks:
            sink.add_frame(images, info)


def fan_out(sinks: Sequence[FrameSink]) -> FrameSink | None:
    """None for no sink, the sink itself for one, else a ``FanOut`` over them."""
    if not sinks:
        return None
    return sinks[0] if len(sinks) == 1 else FanOut(sinks)
