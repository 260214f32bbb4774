"""Stand-in policies for the LIBERO tasks T3-T8, one file per task (shared parts: ``common.py``)."""

from __future__ import annotations

from compliantvla.policies.scripted.base import ScriptedPolicy
from compliantvla.policies.scripted.libero.t3_bowl_drawer_to_plate import BowlDrawerToPlatePolicy
from compliantvla.policies.scripted.libero.t4_open_middle_drawer import OpenMiddleDrawerPolicy
from compliantvla.policies.scripted.libero.t5_open_top_drawer_put_bowl import OpenTopDrawerPutBowlPolicy
from compliantvla.policies.scripted.libero.t6_push_plate_to_stove import PushPlateToStovePolicy
from compliantvla.policies.scripted.libero.t7_bowl_in_bottom_drawer_close import BowlInBottomDrawerClosePolicy
from compliantvla.policies.scripted.libero.t8_mug_in_microwave_close import MugInMicrowavePolicy

LIBERO_STAND_INS: dict[str, type[ScriptedPolicy]] = {
    "T3": BowlDrawerToPlatePolicy,
    "T4": OpenMiddleDrawerPolicy,
    "T5": OpenTopDrawerPutBowlPolicy,
    "T6": PushPlateToStovePolicy,
    "T7": BowlInBottomDrawerClosePolicy,
    "T8": MugInMicrowavePolicy,
}
