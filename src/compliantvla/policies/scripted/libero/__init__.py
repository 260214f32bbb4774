"""Stand-in policies for the LIBERO tasks T3-T8, one file per task (shared parts: ``common.py``)."""

from __future__ import annotations

from compliantvla.policies.scripted.base import ScriptedPolicy
from compliantvla.policies.scripted.libero.t3_bowl_drawer_to_plate import BowlDrawerToPlatePolicy
from compliantvla.policies.scripted.libero.t4_open_middle_drawer import OpenMiddleDrawerPolicy
from compliantvla.policies.scripted.libero.t5_open_top_drawer_put_bowl import OpenTopDrawerPutBowlPolicy
from compliantvla.policies.scripted.libero.t6_push_plate_to_stove import PushPlateToStovePolicy
from compliantvla.policies.scripted.libero.t7_bowl_in_bottom_drawer_close import BowlInBottomDrawerClosePolicy
from compliantvla.policies.scripted.libero.t8_mug_in_microwave_close import MugInMicrowavePolicy
from compliantvla.tasks import stand_in_class, task_ids

__all__ = [
    "LIBERO_STAND_INS",
    "BowlDrawerToPlatePolicy",
    "BowlInBottomDrawerClosePolicy",
    "MugInMicrowavePolicy",
    "OpenMiddleDrawerPolicy",
    "OpenTopDrawerPutBowlPolicy",
    "PushPlateToStovePolicy",
]

# the task registry's LIBERO stand-ins (compliantvla/tasks.py), by id
LIBERO_STAND_INS: dict[str, type[ScriptedPolicy]] = {t: stand_in_class(t) for t in task_ids("libero")}
