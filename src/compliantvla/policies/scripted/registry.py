"""Which stand-in policy drives which task."""

from __future__ import annotations

from compliantvla.policies.scripted.base import Imperfections, ScriptedPolicy
from compliantvla.policies.scripted.libero import LIBERO_STAND_INS
from compliantvla.policies.scripted.maniskill.peg_insertion import PegInsertionPolicy
from compliantvla.policies.scripted.maniskill.plug_charger import PlugChargerPolicy
from compliantvla.policies.scripted.r1_push import PushBoxPolicy
from compliantvla.policies.scripted.r2_wipe import WipeBoardPolicy

STAND_INS: dict[str, type[ScriptedPolicy]] = {"R1": PushBoxPolicy, "R2": WipeBoardPolicy}
# ManiSkill3 (envs/maniskill.py); pure numpy, importing them does not import ManiSkill
STAND_INS.update({"T1": PegInsertionPolicy, "T2": PlugChargerPolicy})
# LIBERO (envs/libero.py); pure numpy, importing them does not import LIBERO
STAND_INS.update(LIBERO_STAND_INS)


def stand_in(task_id: str, severity: float = 1.0) -> ScriptedPolicy:
    """The scripted stand-in policy for ``task_id`` at ``severity`` (0 = clean)."""
    try:
        cls = STAND_INS[task_id]
    except KeyError:
        raise ValueError(f"no stand-in policy for task {task_id!r}; known: {sorted(STAND_INS)}") from None
    return cls(imperfections=Imperfections(severity=severity))
