"""Shared base of the ManiSkill stand-ins: waypoints with a TCP orientation each.

The MuJoCo stand-ins hold one orientation; grasp-and-insert needs a different TCP rotation per
phase (turn to the grasp, carry the object into the hole's orientation). ``PoseWaypoint`` adds
``rot`` (base_R_tcp) to ``Waypoint``; ``PoseScriptedPolicy.infer`` is ``ScriptedPolicy.infer`` with
the rotation predicted along the chunk too (each row turns by at most ``max_rot_step_rad`` toward
the waypoint's rotation, and the rows after it account for the turn made), so an open-loop chunk
does not repeat the whole remaining rotation in every row. The imperfection model (bias, noise,
depth overshoot, latency, open-loop chunks) is the shared one, unchanged: noise is added to the
translation only, as in the base class.

The geometry follows ManiSkill's motion-planning solutions
(``mani_skill/examples/motionplanning/panda/solutions/{peg_insertion_side,plug_charger}.py``):
grasp from above with the fingers closing across the object, carry the object to a pre-insertion
pose on the goal's axis, refine on the measured object pose, push in along the axis. The
grasp-to-object transform is measured from the privileged object pose after the grasp, so the
carrying targets are closed-loop on the object pose at every chunk (every ``replan_steps``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.formats import POSITION_SCALE_M, ROTATION_SCALE_RAD, ActionChunk
from compliantvla.policies.scripted.base import ScriptedPolicy, Waypoint
from compliantvla.rotations import orientation_error, rotvec_to_mat

DOWN = np.array([0.0, 0.0, -1.0])


@dataclass
class PoseWaypoint(Waypoint):
    """A ``Waypoint`` with the TCP rotation to reach on the way (``None``: keep the current one)."""

    rot: np.ndarray | None = None


def grasp_rotation(closing_base: np.ndarray, current_rot_base: np.ndarray) -> np.ndarray:
    """Top-down grasp rotation base_R_tcp: z down, y along ``closing`` (sign nearest the current y)."""
    y = np.array([closing_base[0], closing_base[1], 0.0])
    y /= np.linalg.norm(y)
    if y @ current_rot_base[:, 1] < 0:
        y = -y
    z = DOWN
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


@dataclass
class PoseScriptedPolicy(ScriptedPolicy):
    """``ScriptedPolicy`` whose waypoints carry orientations (see the module docstring)."""

    max_rot_step_rad: float = 0.08  # per env step; pd_ee_delta_pose allows 0.1 rad
    # Fraction of each row's motion the stand-in expects the arm to make within that env step.
    # ManiSkill's controllers re-base every delta on the measured pose and lag (pd_ee_delta_pose
    # makes 25-40 % of a row in 50 ms), so a stand-in that predicted perfect tracking would stop
    # commanding early. 0.3 was the best of 0.7 / 0.4 / 0.3 on T1 (seeds 0-5); a tracker that
    # follows fully is commanded up to 1 / 0.3 of the remaining error per chunk and is corrected
    # at the next chunk.
    tracking_gain: float = 0.3
    # The same for the rotation rows (None: ``tracking_gain``). pd_ee_delta_pose makes ~45 % of a
    # turn per env step; predicting 30 % overshot a large turn by ~1.5 deg as it converged.
    rot_tracking_gain: float | None = None

    def infer(self, obs) -> ActionChunk:
        waypoints = self.plan(obs)
        p = obs.ee_pos_base_m.copy()
        self.advance_stage(waypoints, p)
        rows = []
        stage, pred, pred_rot = self.stage, p.copy(), obs.ee_rot_base.copy()
        rot_gain = self.tracking_gain if self.rot_tracking_gain is None else self.rot_tracking_gain
        for _ in range(self.horizon):
            if stage >= len(waypoints):
                grip = waypoints[-1].gripper if waypoints else -1.0
                rows.append(np.concatenate([np.zeros(6), [grip]]))
                continue
            wp = waypoints[stage]
            delta, pred_next = self.row(wp, pred)
            pred = pred + self.tracking_gain * (pred_next - pred)
            rot_row = np.zeros(3)
            target_rot = getattr(wp, "rot", None)
            if target_rot is not None:
                err = orientation_error(target_rot, pred_rot)
                ang = float(np.linalg.norm(err))
                rot_row = err * (self.max_rot_step_rad / ang) if ang > self.max_rot_step_rad else err
                pred_rot = rotvec_to_mat(rot_gain * rot_row) @ pred_rot
            if wp.passed_by(pred, self.bias_m):
                stage += 1
            rows.append(
                np.concatenate([delta / POSITION_SCALE_M, rot_row / ROTATION_SCALE_RAD, [wp.gripper]])
            )
        return self.finish_chunk(rows)


def carry_target(
    obj_goal_pos: np.ndarray,
    obj_goal_rot: np.ndarray,
    obj_pos: np.ndarray,
    obj_rot: np.ndarray,
    tcp_pos: np.ndarray,
    tcp_rot: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """TCP pose that puts the grasped object at (goal_pos, goal_rot), keeping the grasp as it is now."""
    rel_p = obj_rot.T @ (tcp_pos - obj_pos)  # obj_T_tcp
    rel_r = obj_rot.T @ tcp_rot
    return obj_goal_pos + obj_goal_rot @ rel_p, obj_goal_rot @ rel_r
