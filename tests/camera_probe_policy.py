"""A policy for the HIL camera test: R2's stand-in that asks for camera images and keeps what it got.

``compliantvla run --policy camera_probe_policy:make`` (with ``tests/`` on ``PYTHONPATH``) builds it
in the client's process; each ``infer`` appends the images it received to ``$CVLA_IMAGE_PROBE``
(an ``.npz`` rewritten per call: ``wrist``, ``overview`` stacks (n, 224, 224, 3), ``step``), then
answers with the stand-in's chunk. The images are not used for the action (the stand-in reads the
simulator's state), only recorded, so the test sees exactly what a VLA would have been sent.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from compliantvla.policies.scripted.registry import stand_in


class CameraProbePolicy:
    needs_images = True
    name = "camera-probe"

    def __init__(self) -> None:
        self.inner = stand_in("R2", 1.0)
        self.path = os.environ["CVLA_IMAGE_PROBE"]
        self.seen: dict[str, list[np.ndarray]] = {"wrist": [], "overview": [], "step": []}

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def infer(self, obs: Any) -> Any:
        for key in ("wrist", "overview"):
            img = obs.images.get(key)
            self.seen[key].append(np.zeros((0,)) if img is None else np.array(img))
        self.seen["step"].append(np.array(obs.step))
        np.savez(self.path, **{k: np.stack(v) for k, v in self.seen.items()})
        return self.inner.infer(obs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def make() -> CameraProbePolicy:
    return CameraProbePolicy()
