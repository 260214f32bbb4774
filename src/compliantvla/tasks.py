"""The task registry: every task id, its backend, and where its env and its stand-in policy live.

This is the one list of task ids; the CLI, ``evaluation/runner.py``, ``envs/mujoco/tasks.py`` and
``policies/scripted/registry.py`` derive theirs from it. Env and stand-in are named by import path
(``"module:attribute"``) and imported only when built, so validating a task list never imports a
simulator. Each backend keeps its own per-task parameters (``envs/libero.py::LIBERO_TASKS``,
``envs/maniskill.py::MANISKILL_TASKS``, the ``TaskSpec`` of each MuJoCo scene); their keys are
these ids (tests/test_formats.py checks).

This module imports nothing from compliantvla at import time.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

BACKENDS: tuple[str, ...] = ("mujoco", "maniskill", "libero")


@dataclass(frozen=True)
class TaskEntry:
    """One task: which backend runs it, how to build its env, which stand-in policy drives it.

    Attributes:
        task_id: the id used on the command line and in results ("R1", "T3", ...).
        backend: one of ``BACKENDS``.
        env_factory: ``"module:attribute"`` of the env class; built as
            ``attribute(*env_args, render=render)``.
        env_args: positional arguments of the env factory (a backend class that serves several
            tasks takes the task id).
        stand_in: ``"module:attribute"`` of the scripted stand-in policy class, or None where
            none is written (T2b).
    """

    task_id: str
    backend: str
    env_factory: str
    env_args: tuple[str, ...] = ()
    stand_in: str | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {self.backend!r}")


_SCRIPTED = "compliantvla.policies.scripted"
_MANISKILL_ENV = "compliantvla.envs.maniskill:ManiSkillEnv"
_LIBERO_ENV = "compliantvla.envs.libero:LiberoEnv"


# each scene class is one task (its TaskSpec); ManiSkill and LIBERO have one class taking the id
def _mujoco(task_id: str, scene: str, stand_in: str) -> TaskEntry:
    return TaskEntry(task_id, "mujoco", f"compliantvla.envs.mujoco.{scene}", (), f"{_SCRIPTED}.{stand_in}")


def _maniskill(task_id: str, stand_in: str | None) -> TaskEntry:
    path = None if stand_in is None else f"{_SCRIPTED}.maniskill.{stand_in}"
    return TaskEntry(task_id, "maniskill", _MANISKILL_ENV, (task_id,), path)


def _libero(task_id: str, stand_in: str) -> TaskEntry:
    return TaskEntry(task_id, "libero", _LIBERO_ENV, (task_id,), f"{_SCRIPTED}.libero.{stand_in}")


TASKS: dict[str, TaskEntry] = {
    e.task_id: e
    for e in (
        # our own MuJoCo scenes
        _mujoco("R1", "r1_push:PushBox", "r1_push:PushBoxPolicy"),
        _mujoco("R2", "r2_wipe:WipeBoard", "r2_wipe:WipeBoardPolicy"),
        # ManiSkill3
        _maniskill("T1", "peg_insertion:PegInsertionPolicy"),
        _maniskill("T2", "plug_charger:PlugChargerPolicy"),
        _maniskill("T2b", None),
        # LIBERO
        _libero("T3", "t3_bowl_drawer_to_plate:BowlDrawerToPlatePolicy"),
        _libero("T4", "t4_open_middle_drawer:OpenMiddleDrawerPolicy"),
        _libero("T5", "t5_open_top_drawer_put_bowl:OpenTopDrawerPutBowlPolicy"),
        _libero("T6", "t6_push_plate_to_stove:PushPlateToStovePolicy"),
        _libero("T7", "t7_bowl_in_bottom_drawer_close:BowlInBottomDrawerClosePolicy"),
        _libero("T8", "t8_mug_in_microwave_close:MugInMicrowavePolicy"),
    )
}
TASK_IDS: tuple[str, ...] = tuple(TASKS)


class UnknownTaskError(ValueError):
    """A task id that is not in the registry (the message lists the known ones)."""


def _known() -> str:
    return ", ".join(TASK_IDS)


def task_entry(task_id: str) -> TaskEntry:
    """The registry entry of ``task_id``; raises UnknownTaskError listing the known ids."""
    try:
        return TASKS[task_id]
    except (KeyError, TypeError):
        raise UnknownTaskError(f"unknown task {task_id!r}; known tasks: {_known()}") from None


def validate_task_ids(task_ids: Iterable[str]) -> None:
    """Raise UnknownTaskError naming every unknown id in ``task_ids`` and listing the known ones."""
    unknown = [t for t in task_ids if t not in TASKS]
    if unknown:
        raise UnknownTaskError(f"unknown task(s) {', '.join(map(str, unknown))}; known tasks: {_known()}")


def task_ids(backend: str | None = None) -> tuple[str, ...]:
    """Every task id, or those of one backend, in registry order."""
    if backend is not None and backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    return tuple(t for t, e in TASKS.items() if backend is None or e.backend == backend)


def load(path: str) -> Any:
    """The object an import path ``"package.module:attribute"`` names (imports the module)."""
    module, sep, attr = path.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"import path must be 'module:attribute', got {path!r}")
    return getattr(importlib.import_module(module), attr)


def make_env(task_id: str, render: bool = False) -> Any:
    """A fresh env (``envs.base.Env``) for ``task_id``; its backend is imported only now."""
    entry = task_entry(task_id)
    return load(entry.env_factory)(*entry.env_args, render=render)


def stand_in_class(task_id: str) -> type:
    """The scripted stand-in policy class of ``task_id``; ValueError if the task has none."""
    entry = task_entry(task_id)
    if entry.stand_in is None:
        with_one = [t for t, e in TASKS.items() if e.stand_in is not None]
        raise ValueError(f"no stand-in policy for task {task_id!r}; known: {with_one}")
    return load(entry.stand_in)
