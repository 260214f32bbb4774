"""Which stand-in policy drives which task: the task registry's ``stand_in`` (``compliantvla/tasks.py``)."""

from __future__ import annotations

from compliantvla.policies.scripted.base import Imperfections, ScriptedPolicy
from compliantvla.tasks import TASKS, stand_in_class

# Every stand-in there is (pure numpy: importing them imports neither ManiSkill nor LIBERO).
STAND_INS: dict[str, type[ScriptedPolicy]] = {
    t: stand_in_class(t) for t, entry in TASKS.items() if entry.stand_in is not None
}


def stand_in(task_id: str, severity: float = 1.0) -> ScriptedPolicy:
    """The scripted stand-in policy for ``task_id`` at ``severity`` (0 = clean)."""
    return stand_in_class(task_id)(imperfections=Imperfections(severity=severity))
