"""A proximity sensor for MuJoCo backends: the gap between the hand and what lies ahead of it.

The adaptor's approach limiter (``motion.ApproachLimiter`` with ``gate="proximity"``) slows the
TCP down before a first touch. It needs to know how far the next surface is along the direction
the hand moves: on a real arm a wrist depth camera (a RealSense D405 on the Franka hand) or a
time-of-flight sensor gives it, with the gripper and a grasped object masked out of the image.

This is that sensor modelled in MuJoCo: three parallel rays along a direction, from the TCP and
from beside it at each finger (what touches first is often a fingertip, not the point between
them), cast with ``mj_ray``; geoms of the robot and of a body a finger touches (held or
pushed) are transparent (the ray continues behind them), as are geoms that cannot collide
(visual meshes, markers). The reading is
the shortest distance from where a ray last left the hand (the tool's surface along that ray:
fingers, a held eraser) to the first other collidable geom: 0 when touching, ``inf`` beyond the
range.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

_MAX_CROSSINGS = 16  # geoms a ray may pass through before giving up (robot links, visual shells)
_STEP_M = 1e-5  # restart a ray just past the geom it met


def subtree_body_ids(model: mujoco.MjModel, root_body_id: int) -> set[int]:
    """Ids of ``root_body_id`` and every body below it."""
    ids = {root_body_id}
    for b in range(model.nbody):
        p = b
        while p > 0:
            if p in ids:
                ids.add(b)
                break
            p = int(model.body_parentid[p])
    return ids


class MujocoProximity:
    """Distance [m] from the hand's surface to the first other collidable geom along a direction.

    ``robot_body_ids``: the arm and hand (transparent); ``left_finger_body_ids`` /
    ``right_finger_body_ids``: a body touching a finger is held (or pushed) and transparent too.
    ``origin_site_id``: the TCP site the ray starts from. Directions are in the world frame.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        origin_site_id: int,
        robot_body_ids: set[int],
        left_finger_body_ids: set[int],
        right_finger_body_ids: set[int],
        max_range_m: float = 0.15,
    ) -> None:
        self.model, self.data = model, data
        self.origin_site_id = origin_site_id
        self.max_range_m = max_range_m
        self._robot = np.zeros(model.nbody, dtype=bool)
        self._robot[list(robot_body_ids)] = True
        self._finger = np.zeros(model.nbody, dtype=bool)
        self._finger[list(left_finger_body_ids | right_finger_body_ids)] = True
        self._collidable = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
        self._geomid = np.array([-1], dtype=np.int32)
        self._pnt = np.zeros(3)
        self._vec = np.zeros(3)
        # the finger bodies whose positions place the side rays (their first ids: the fingers)
        self._left_id = min(left_finger_body_ids)
        self._right_id = min(right_finger_body_ids)

    def held_body_ids(self) -> set[int]:
        """Bodies in contact with a finger: grasped (they move with the hand; a mug held by its
        handle touches one finger pad at a time) or pushed (the hand touches them already)."""
        m, d = self.model, self.data
        b1 = m.geom_bodyid[d.contact.geom1[: d.ncon]]
        b2 = m.geom_bodyid[d.contact.geom2[: d.ncon]]
        held = b2[self._finger[b1] & ~self._robot[b2]].tolist()
        held += b1[self._finger[b2] & ~self._robot[b1]].tolist()
        return set(held)

    def gap_m(self, direction: np.ndarray) -> float:
        """The gap along ``direction`` (world frame, any length > 0); ``inf`` beyond the range."""
        return self._gap(direction, self.held_body_ids())

    def gaps_m(self, directions: np.ndarray) -> np.ndarray:
        """``gap_m`` along each row of ``directions`` (k, 3), from one look at what the hand holds."""
        held = self.held_body_ids()
        return np.array([self._gap(u, held) for u in directions], dtype=np.float64)

    def _gap(self, direction: np.ndarray, held: set[int]) -> float:
        n = math.sqrt(float(direction @ direction))
        if not (n > 1e-9 and math.isfinite(n)):
            return math.inf
        d = self.data
        vec = self._vec
        np.divide(direction, n, out=vec)
        tcp = d.site_xpos[self.origin_site_id]
        # side origins: beside the TCP at each finger's lateral offset (across the closing axis)
        left = d.xpos[self._left_id]
        right = d.xpos[self._right_id]
        across = left - right
        across -= (across @ vec) * vec  # the side rays stay parallel, whatever the direction
        mid = 0.5 * (left + right)
        lateral = mid - tcp
        lateral -= (lateral @ vec) * vec
        best = self._ray(tcp, vec, held)
        for side in (0.5, -0.5):
            best = min(best, self._ray(tcp + lateral + side * across, vec, held))
        return best

    def _ray(self, origin: np.ndarray, vec: np.ndarray, held: set[int]) -> float:
        m, d = self.model, self.data
        travelled = 0.0
        left_hand_at = 0.0  # where the ray last left a robot (or held) geom
        for _ in range(_MAX_CROSSINGS):
            np.add(origin, travelled * vec, out=self._pnt)
            dist = mujoco.mj_ray(m, d, self._pnt, vec, None, 1, -1, self._geomid)
            g = int(self._geomid[0])
            if g < 0 or dist < 0:
                return math.inf
            travelled += dist
            if travelled - left_hand_at > self.max_range_m:
                return math.inf
            body = int(m.geom_bodyid[g])
            if self._robot[body] or body in held:
                left_hand_at = travelled
            elif self._collidable[g]:
                return max(travelled - left_hand_at, 0.0)
            travelled += _STEP_M
        return math.inf
