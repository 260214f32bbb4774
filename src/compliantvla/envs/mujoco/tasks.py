"""Our own MuJoCo tasks by id, derived from the task registry (``compliantvla/tasks.py``)."""

from __future__ import annotations

from compliantvla.envs.mujoco.scene import FrankaScene
from compliantvla.tasks import load, task_entry, task_ids

TASKS: dict[str, type[FrankaScene]] = {t: load(task_entry(t).env_factory) for t in task_ids("mujoco")}
