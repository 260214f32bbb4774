"""What the LIBERO stand-ins share: gripper orientations and the privileged reads they use.

All positions are in the robot base frame (``envs/libero.py``). The stand-ins read the simulator
through ``obs.privileged["env"]`` (body, geom, site and joint reads); real policies never see it.

OSC (the baseline controller) moves only a fraction of the commanded delta per env step (about
0.6 cm at |a| = 0.4), so the stand-ins' "reached" tolerances are centimetre-sized and each
waypoint carries a step budget (``max_steps``) after which the script moves on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from compliantvla.policies.scripted.base import ScriptedPolicy, Waypoint
from compliantvla.rotations import axis_angle_to_mat

OPEN, CLOSE = -1.0, 1.0
UP = np.array([0.0, 0.0, 1.0])
# tol_m of a hold (gripper closing or opening in place): never "reached", it ends by its
# max_steps (Waypoint: tol_m <= 0)
HOLD_TOL_M = -1.0


def rot_from_axes(x_axis: np.ndarray, y_axis: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """base_R_ee from the grip site's axes in the base frame (z: approach, x: finger opening)."""
    return np.column_stack([x_axis, y_axis, z_axis]).astype(np.float64)


# Gripper pointing down, fingers opening along the base y axis (LIBERO's start orientation).
TOP_DOWN = rot_from_axes(np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]))


def top_down(yaw_rad: float = 0.0) -> np.ndarray:
    """Top-down gripper turned by ``yaw_rad`` about the base z axis."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ TOP_DOWN


def facing(approach: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Gripper pitched 90 degrees: approach (ee z) along the horizontal ``approach``.

    The fingers of robosuite's Panda open along the grip site's x axis. ``roll_rad`` = 0: fingers
    one above the other (x points down); pi/4: diagonal, which keeps the 20 cm hand's lower edge
    7 cm below the TCP instead of 10 cm (clear of objects lying in front of a drawer). Turning the
    other way from LIBERO's start pose drives joint 7 into its 2.9 rad limit, where OSC stops.
    """
    z = np.asarray(approach, dtype=np.float64)
    z = z / np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    side = np.cross(down, z)  # horizontal, perpendicular to the approach
    x = np.cos(roll_rad) * down + np.sin(roll_rad) * side
    return rot_from_axes(x, np.cross(z, x), z)


def env_of(obs):
    """The LIBERO env behind a stand-in's observation (privileged)."""
    return obs.privileged["env"]


@dataclass
class LiberoScriptedPolicy(ScriptedPolicy):
    """``ScriptedPolicy`` with deltas sized for how far LIBERO's arm gets in one env step.

    Each row is relative to the pose at which it starts (robosuite OSC), and OSC covers only about
    a third of a row's delta within the 50 ms step (0.6 cm of 2 cm at |a| = 0.4); the rest is
    dropped when the next row re-anchors the target. The LIBERO demonstrations VLAs are trained on
    were recorded through the same controller, so their actions are correspondingly larger than the
    motion they produce. The stand-in does the same: it plans the motion it expects (``step_m``
    per env step, its prediction advances by that) and commands ``delta / tracking_gain``.
    """

    tracking_gain: float = 0.35  # fraction of a row's delta the arm covers in one env step

    def row(self, wp: Waypoint, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        delta, nxt = super().row(wp, pred)
        return delta / self.tracking_gain, nxt


def rim_grasp_point(env, obj: str, side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A bowl's rim point on ``side`` (unit, horizontal) and the bowl centre, base frame [m].

    The rim is the ring of thin box geoms highest on the body; the grasp point is the ring geom
    farthest along ``side`` from the centre (fingers then close across the wall).
    """
    m, d = env.model, env.data
    body = m.body(f"{obj}_main").id
    centre = env.body_pos_base(f"{obj}_main")
    gids = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g] != 0]
    top_z = max(float(d.geom_xpos[g][2]) for g in gids)
    ring = [g for g in gids if float(d.geom_xpos[g][2]) > top_z - 0.005]
    best = max(ring, key=lambda g: float((d.geom_xpos[g][:2] - d.xpos[body][:2]) @ side[:2]))
    top = float(d.geom_xpos[best][2] + m.geom_size[best][2])
    p = env.world_R_base.T @ (d.geom_xpos[best] - env.world_p_base)
    p[2] = env.world_R_base.T.dot(np.array([0.0, 0.0, top]) - env.world_p_base)[2]
    return p, centre


def drawer_side_axis(env, drawer_body: str) -> np.ndarray:
    """Unit horizontal axis across a LIBERO cabinet drawer (its local x), pointing toward the robot."""
    rot = env.world_R_base.T @ env.data.xmat[env.model.body(drawer_body).id].reshape(3, 3)
    v = np.array([rot[0, 0], rot[1, 0], 0.0])
    v /= np.linalg.norm(v)
    return v if v[0] < 0 else -v


def yaw_to_fingers(axis: np.ndarray) -> float:
    """Yaw for ``top_down`` that makes the fingers open along the horizontal ``axis`` (smallest turn)."""
    yaw = float(np.arctan2(axis[1], axis[0]) - np.pi / 2)  # TOP_DOWN's fingers open along +y
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)  # the fingers are symmetric: +-90 degrees


def drawer_open_axis(env, drawer_body: str) -> np.ndarray:
    """Unit horizontal direction in which a LIBERO cabinet drawer slides open (its local -y), base frame."""
    rot = env.world_R_base.T @ env.data.xmat[env.model.body(drawer_body).id].reshape(3, 3)
    u = -np.array([rot[0, 1], rot[1, 1], 0.0])
    return u / np.linalg.norm(u)


def pull_drawer_waypoints(
    handle: np.ndarray,
    pull_axis: np.ndarray,
    pull_m: float = 0.19,
    standoff_m: float = 0.08,
    grasp_depth_m: float = 0.008,
    release: bool = False,
    speed: float = 1.0,
) -> list[Waypoint]:
    """Grasp a drawer's handle bar from the front with a pitched hand (``facing``) and pull it open.

    The hand's orientation is the caller's (``facing(-pull_axis, pi/4)``). With ``release`` the
    fingers open at the end and the hand backs off along the pull axis and up. ``speed`` scales
    the believed motion per env step of the free-space and pull segments.
    """
    pre = handle + standoff_m * pull_axis
    grasp = handle - grasp_depth_m * pull_axis
    end = grasp + pull_m * pull_axis
    wps = [
        Waypoint(
            pos=pre + np.array([0.0, 0.0, 0.03]),
            step_m=0.012 * speed,
            tol_m=0.015,
            gripper=OPEN,
            name="above",
            max_steps=60,
        ),
        Waypoint(pos=pre, step_m=0.008 * speed, tol_m=0.008, gripper=OPEN, name="pre", max_steps=30),
        Waypoint(pos=grasp, step_m=0.006, tol_m=0.005, gripper=OPEN, name="in", max_steps=40),
        Waypoint(pos=grasp, step_m=0.004, tol_m=HOLD_TOL_M, gripper=CLOSE, name="close", max_steps=10),
        Waypoint(
            pos=end,
            step_m=0.008 * speed,
            tol_m=0.012,
            gripper=CLOSE,
            name="pull",
            max_steps=60 if release else 200,
        ),
    ]
    if release:
        wps += [
            Waypoint(pos=end, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="let go", max_steps=10),
            Waypoint(
                pos=end + 0.08 * pull_axis,
                step_m=0.01,
                tol_m=0.015,
                gripper=OPEN,
                name="back off",
                max_steps=20,
            ),
            Waypoint(
                pos=end + 0.08 * pull_axis + np.array([0.0, 0.0, 0.1]),
                step_m=0.012,
                tol_m=0.02,
                gripper=OPEN,
                name="up",
                max_steps=20,
            ),
        ]
    return wps


def hold_while_turning(wp: Waypoint, turning: bool, names: tuple[str, ...]) -> Waypoint:
    """An approach waypoint named in ``names`` is not reached while the hand is still turning.

    The stand-in's orientation target moves in steps of at most 0.1 rad per row and OSC covers
    part of it; where the approach is short (T7: bowl close to the start pose) the fingers were
    still 17 degrees off when they closed and the bowl slipped out. Holding the waypoint until the
    hand has turned costs a few steps only where it is needed.
    """
    if turning and wp.name in names:
        return replace(wp, tol_m=HOLD_TOL_M)
    return wp


def pitched(approach: np.ndarray, pitch_down_rad: float, roll_rad: float) -> np.ndarray:
    """``facing(approach, roll_rad)`` tilted so the approach points ``pitch_down_rad`` below horizontal."""
    r = facing(approach, roll_rad)
    side = np.cross(np.array([0.0, 0.0, -1.0]), r[:, 2])
    side /= np.linalg.norm(side)
    # a rotation about the horizontal ``side`` axis; its sign takes the approach downward
    for angle in (pitch_down_rad, -pitch_down_rad):
        rot = axis_angle_to_mat(side, angle)
        if (rot @ r)[2, 2] <= 0.0:
            return rot @ r
    return r


def extent_along(env, geom: str, axis: np.ndarray) -> float:
    """Half-extent of a box geom along a base-frame unit ``axis`` [m]."""
    m, d = env.model, env.data
    g = m.geom(geom).id
    rot = env.world_R_base.T @ d.geom_xmat[g].reshape(3, 3)
    return float(np.abs(axis @ rot) @ m.geom_size[g])
