"""Registry of our own MuJoCo tasks."""

from __future__ import annotations

from compliantvla.envs.mujoco.r1_push import PushBox
from compliantvla.envs.mujoco.r2_wipe import WipeBoard

TASKS = {"R1": PushBox, "R2": WipeBoard}
