"""Stand-in for T3 (LIBERO spatial #4): pick up the black bowl in the top drawer of the wooden
cabinet and place it on the plate (220 env steps).

The top drawer starts open with ``akita_black_bowl_1`` (5.6 g, rim radius 4.8 cm, its top edge
5.2 cm) inside; the drawer's walls rise 5 mm above the rim and leave only 2-4 cm between the rim
and each wall. The open fingers' collision meshes reach 3.95-5.7 cm out from the TCP at its
height and 6.5 cm near the hand, so with the TCP on the rim the outer finger reaches ~10.5 cm
from the bowl's centre: on a side facing a wall it lands on the wall's top edge.

Strategy: top-down grasp of the rim, fingers closing across the bowl's wall, on the side where
the open gripper keeps the most clearance from everything around the bowl (drawer walls, the
cabinet, the other bowl on it): points on the surfaces of the gripper's collision geoms (fingers
fully open, swept over the descent) are placed at ``n_sides`` candidate sides and their signed
distance to the nearby collision geoms' boxes is measured; sides within ``clearance_slack_m`` of
the best are equally good and the one needing the smallest yaw turn wins (the turn is slow).
That is a side toward a corner of the drawer. If the clearance is under ``want_clearance_m`` the
TCP goes down up to ``max_inset_m`` inward of the rim: the closing outer finger then slides the
light bowl back between the fingers. The descent starts only once the hand is turned and has
settled above the grasp point, the fingers close only at the grasp point, the carry starts only
at the lift height (gates judged on the observation, so the plan holds when the arm lags). The
carry route is the shortest lift -> level move -> straight descent to just above the release
point that keeps the bowl (its geoms, rigid in the hand) ``carry_clearance_m`` clear of
everything: it clears the drawer's front panel, which lies toward the plate. Then it lowers
until the bowl's bottom is just above the plate, opens and backs off.

Measured pitfalls (baseline, OSC_POSE): with the grasp on the side toward the robot (the earlier
version) the outer finger landed on the near side wall (``wooden_cabinet_1_g15``) in 3 of 10 init
states (descent stalled 2.7 cm high with +20 N, grasp missed). Without the settle gate the arm
arrives above the grasp point with ~0.8 cm per step and overshoots by ~1.5 cm as it descends.
Near full reach (TCP x > 0.76 m) OSC can stall for tens of steps after an overshoot (commanded
back and down, it does not move): ``free_step_m`` 0.016 did that in 4 of 10 init states, 0.012
in none. Init state 5 has the bowl tilted 10 degrees (rim +-8 mm): the rim is read per geom.
The cabinet's pose is not part of LIBERO's init state (it is re-sampled at each env reset, by
~1 cm), so the drawer walls move relative to the bowl between a fresh and a reused env; the side
is chosen from the live geometry. A closed gripper reads ~0 opening when it missed, ~6 mm on a
drawer wall, more on the bowl's rim.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    HOLD_TOL_M,
    OPEN,
    UP,
    LiberoScriptedPolicy,
    env_of,
    top_down,
    yaw_to_fingers,
)
from compliantvla.rotations import orientation_error

BOWL = "akita_black_bowl_1"
PLATE = "plate_1_main"
TCP_SITE = "gripper0_grip_site"
GRIPPER_PREFIX = "gripper0_"
ROBOT_PREFIX = "robot0_"
BOWL_BOTTOM_BELOW_ORIGIN_M = 0.0016


def _geom_corners_world(m, d, g: int) -> np.ndarray:
    """The 8 corners of a geom's bounding box (its local AABB, oriented with the geom), world [m]."""
    centre, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
    local = np.array([centre + np.array(s) * half for s in itertools.product([-1.0, 1.0], repeat=3)])
    return d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T


def _open_finger_shift(m, d, body: int) -> np.ndarray:
    """World shift that takes a finger body (or a body on it) from its slide joint's position to
    fully open (the limit farthest from 0); zero for bodies on no slide joint."""
    while body > 0:
        for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
            if m.jnt_type[j] == 2:  # slide
                lo, hi = m.jnt_range[j]
                target = hi if abs(hi) >= abs(lo) else lo
                axis = d.xmat[body].reshape(3, 3) @ m.jnt_axis[j]
                return (target - d.qpos[m.jnt_qposadr[j]]) * axis
        body = int(m.body_parentid[body])
    return np.zeros(3)


def _triangle_points(tri: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points covering a triangle (3, 3) no more than ``spacing_m`` apart along its edges."""
    n = max(1, int(np.ceil(max(np.linalg.norm(tri[i] - tri[i - 1]) for i in range(3)) / spacing_m)))
    ij = np.array([(i, j) for i in range(n + 1) for j in range(n + 1 - i)], dtype=np.float64) / n
    return tri[0] + ij[:, :1] * (tri[1] - tri[0]) + ij[:, 1:] * (tri[2] - tri[0])


def gripper_points_tcp(env, spacing_m: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Points on the surfaces of the gripper's collision geoms with the fingers fully open, TCP
    frame [m], and which of them are on a finger (mesh faces; boxes' faces)."""
    m, d = env.model, env.data
    s = m.site(TCP_SITE).id
    rot, pos = d.site_xmat[s].reshape(3, 3), d.site_xpos[s]
    pts, finger = [], []
    for g in range(m.ngeom):
        if not m.geom(g).name.startswith(GRIPPER_PREFIX) or (
            m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0
        ):
            continue
        if m.geom_type[g] == 7:  # mesh
            mid = m.geom_dataid[g]
            verts = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
            faces = m.mesh_face[m.mesh_faceadr[mid] : m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
            local = np.concatenate([_triangle_points(verts[f], spacing_m) for f in faces])
            world = d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T
        else:  # its bounding box's faces, two triangles each
            c = _geom_corners_world(m, d, g).reshape(2, 2, 2, 3)
            quads = [c[0], c[1], c[:, 0], c[:, 1], c[:, :, 0], c[:, :, 1]]
            tris = [t for q in quads for t in (q[[0, 0, 1], [0, 1, 1]], q[[0, 1, 1], [0, 0, 1]])]
            world = np.concatenate([_triangle_points(t, spacing_m) for t in tris])
        shift = _open_finger_shift(m, d, int(m.geom_bodyid[g]))
        pts.append((world + shift - pos) @ rot)
        finger.append(np.full(len(world), bool(np.any(shift))))
    pts_all, finger_all = np.concatenate(pts), np.concatenate(finger)
    # one point per voxel of 0.6 spacing (the mesh's small faces give crowded points)
    _, keep = np.unique(np.floor(pts_all / (0.6 * spacing_m)), axis=0, return_index=True)
    return pts_all[keep], finger_all[keep]


def obstacle_boxes(env, exclude_body: str, near_world: np.ndarray, radius_m: float = 0.3):
    """Oriented boxes (centre, rotation, half sizes; world) of collision geoms near a point.

    Skips the robot, the gripper and the body ``exclude_body`` (the object to be grasped).
    """
    m, d = env.model, env.data
    skip = m.body(exclude_body).id
    boxes = []
    for g in range(m.ngeom):
        name = m.geom(g).name
        if m.geom_bodyid[g] == skip or name.startswith((GRIPPER_PREFIX, ROBOT_PREFIX)):
            continue
        if (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0) or m.geom_type[g] == 0:
            continue  # no collisions, or a plane (the floor, under the table)
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = d.geom_xpos[g] + rot @ m.geom_aabb[g][:3]
        half = m.geom_aabb[g][3:]
        if np.linalg.norm(centre - near_world) - np.linalg.norm(half) > radius_m:
            continue
        boxes.append((centre, rot, half))
    return boxes


def clearance(points_world: np.ndarray, boxes, cap_m: float = 0.05) -> float:
    """Smallest signed distance from the points to the boxes [m] (negative: inside one), capped."""
    lo, hi = points_world.min(axis=0), points_world.max(axis=0)
    centres = np.array([c for c, _, _ in boxes])
    radii = np.array([float(np.linalg.norm(h)) for _, _, h in boxes])
    gap = np.linalg.norm(np.maximum(np.maximum(lo - centres, centres - hi), 0.0), axis=1) - radii
    near = gap < cap_m  # boxes that could come within the cap of the points' bounding box
    if not near.any():
        return cap_m
    rots = np.array([r for _, r, _ in boxes])[near]
    halves = np.array([h for _, _, h in boxes])[near]
    # (boxes, points, 3): the points in each box's frame, folded about its centre
    q = np.abs((points_world[None] - centres[near][:, None]) @ rots) - halves[:, None]
    outside = np.sqrt(np.sum(np.maximum(q, 0.0) ** 2, axis=2))
    inside = np.minimum(np.maximum(np.maximum(q[..., 0], q[..., 1]), q[..., 2]), 0.0)
    return min(cap_m, float((outside + inside).min()))


def bowl_rim(env, obj: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A bowl's centre and its rim wall: per rim geom (by angle) the midline's top and centre [m].

    The rim is the ring of thin box geoms highest on the bowl; they flare outward (radius 5.2 cm
    at the top edge, 4.7 cm 1.9 cm lower). Base frame; a tilted bowl's rim is lower on one side
    (init state 5: 10 degrees, +-8 mm).
    """
    m, d = env.model, env.data
    body = m.body(f"{obj}_main").id
    up_world = d.xmat[body].reshape(3, 3)[:, 2]
    gids = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g] != 0]
    height = {g: float((d.geom_xpos[g] - d.xpos[body]) @ up_world) for g in gids}
    top = max(height.values())
    ring = [g for g in gids if height[g] > top - 0.005]
    rt, pb = env.world_R_base.T, env.world_p_base
    tops, mids = [], []
    for g in ring:
        rot = d.geom_xmat[g].reshape(3, 3)
        # the box axis closest to the bowl's axis is the geom's height
        k = int(np.argmax(np.abs(rot.T @ up_world)))
        edge = d.geom_xpos[g] + rot[:, k] * m.geom_size[g][k] * np.sign(rot[:, k] @ up_world)
        tops.append(rt @ (edge - pb))
        mids.append(rt @ (d.geom_xpos[g] - pb))
    centre = env.body_pos_base(f"{obj}_main")
    tops, mids = np.array(tops), np.array(mids)
    order = np.argsort(np.arctan2(tops[:, 1] - centre[1], tops[:, 0] - centre[0]))
    return centre, tops[order], mids[order]


def rim_point(centre: np.ndarray, tops: np.ndarray, mids: np.ndarray, angle_rad: float, below_m: float):
    """The rim wall's midline ``below_m`` under its top edge, horizontally at ``angle_rad`` from
    the centre (interpolated between rim geoms), base frame [m]."""
    ang = np.arctan2(tops[:, 1] - centre[1], tops[:, 0] - centre[0])
    i = int(np.searchsorted(ang, angle_rad)) % len(tops)  # the rim geom just after, cyclically
    j = (i - 1) % len(tops)
    span = (ang[i] - ang[j]) % (2 * np.pi) or 2 * np.pi
    t = ((angle_rad - ang[j]) % (2 * np.pi)) / span
    top = (1 - t) * tops[j] + t * tops[i]
    mid = (1 - t) * mids[j] + t * mids[i]
    return top + (mid - top) * below_m / (top[2] - mid[2])


def body_points(env, body: str) -> np.ndarray:
    """The corners of a body's collision geoms' bounding boxes, base frame [m]."""
    m, d = env.model, env.data
    bid = m.body(body).id
    gids = [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and m.geom_contype[g] != 0]
    world = np.concatenate([_geom_corners_world(m, d, g) for g in gids])
    return (world - env.world_p_base) @ env.world_R_base


@dataclass
class BowlDrawerToPlatePolicy(LiberoScriptedPolicy):
    name: str = "scripted-T3"
    grip_below_rim_m: float = 0.012  # TCP this far below the rim's top edge when closing
    approach_above_m: float = 0.05  # TCP this far above the grasp point before descending
    n_sides: int = 36  # candidate grasp sides around the rim
    clearance_slack_m: float = 0.003  # sides this close to the best clearance count as equal
    free_yaw_rad: float = 0.9  # the hand turns this far while travelling to the bowl (~45 steps)
    # clearance traded for each radian of turn beyond that; off: at 0.005-0.01 the turn to the
    # bowl took 40-50 steps instead of up to 90, but a side with 5.6 mm clearance then hit 84 N
    yaw_cost_m_per_rad: float = 0.0
    want_clearance_m: float = 0.015  # the open gripper's clearance from the walls wanted on the way down
    max_inset_m: float = 0.015  # the TCP goes down at most this far inward of the rim for it
    settle_tol_m: float = 0.006  # the descent starts only with the TCP this close above the grasp
    align_tol_rad: float = 0.1  # ... and the hand turned to within this of the grasp yaw
    grasp_tol_m: float = 0.006  # the fingers close only with the TCP this close to the grasp point
    carry_clearance_m: float = 0.015  # the carried bowl's clearance from everything on its path
    via_tol_m: float = 0.01  # the carry's descent starts with the TCP this close to its start
    place_clearance_m: float = 0.015  # bowl bottom this far above the plate's centre when released
    place_approach_m: float = 0.04  # the carry ends this far above the release point
    # believed motion per env step in free space; at 0.016 OSC overshoots near full reach and stalls
    free_step_m: float = 0.012

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._grasp: np.ndarray | None = None

    def choose_grasp(
        self, env, centre: np.ndarray, tops: np.ndarray, mids: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The rim point to grasp (TCP height, base), the unit horizontal direction from the bowl's
        centre to it, and how far inward of it the TCP goes down [m]."""
        pts_tcp, finger = gripper_points_tcp(env)
        # sweep the fingers over the descent: copies raised along the approach axis (TCP -z); the
        # fingers are 5 cm tall, and the hand (its bottom 3 cm above the TCP) only rises
        sweep = np.linspace(0.0, self.approach_above_m, 3)[1:]
        pts_tcp = np.concatenate([pts_tcp, *(pts_tcp[finger] - np.array([0.0, 0.0, h]) for h in sweep)])
        rb, pb = env.world_R_base, env.world_p_base
        boxes = obstacle_boxes(env, f"{BOWL}_main", rb @ centre + pb)

        def side_clearance(tcp: np.ndarray, u: np.ndarray) -> float:
            return clearance((tcp + pts_tcp @ top_down(yaw_to_fingers(u)).T) @ rb.T + pb, boxes)

        scored = []
        for a in np.linspace(-np.pi, np.pi, self.n_sides, endpoint=False):
            u = np.array([np.cos(a), np.sin(a), 0.0])
            rim = rim_point(centre, tops, mids, a, self.grip_below_rim_m)
            yaw = abs(yaw_to_fingers(u))
            # a turn beyond what the hand makes on the way there delays the descent (~3 steps/0.1 rad)
            cost = self.yaw_cost_m_per_rad * max(0.0, yaw - self.free_yaw_rad)
            scored.append((side_clearance(rim, u) - cost, yaw, rim, u))
        best = max(s[0] for s in scored)
        ok = [s for s in scored if s[0] >= best - self.clearance_slack_m]
        _, yaw, rim, u = min(ok, key=lambda s: s[1])
        c0 = side_clearance(rim, u)
        # the outer finger is what comes near the walls: going down inward of the rim buys it room
        # (the closing outer finger then slides the light bowl back between the fingers)
        inset = float(np.clip(self.want_clearance_m - c0, 0.0, self.max_inset_m))
        self.grasp_clearance_m = side_clearance(rim - inset * u, u)
        return rim, u, inset

    def carry_route(
        self, env, grasp: np.ndarray, held_at: np.ndarray, carry_end: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The shortest lift -> level move -> straight descent to ``carry_end`` (TCP points, base)
        that keeps the bowl (rigid in the hand, its point ``held_at`` at the TCP) ``carry_clearance_m``
        clear of everything else.

        Returns the lift's end and the level move's end. The lift from ``grasp`` is straight up.
        """
        bowl = body_points(env, f"{BOWL}_main") - held_at
        rb, pb = env.world_R_base, env.world_p_base
        boxes = obstacle_boxes(env, f"{BOWL}_main", rb @ (0.5 * (grasp + carry_end)) + pb, radius_m=0.4)
        level = carry_end[:2] - grasp[:2]
        span = float(np.linalg.norm(level))

        def clear(lift_end: np.ndarray, via: np.ndarray) -> bool:
            path = [lift_end + t * (via - lift_end) for t in np.linspace(0.0, 1.0, 4)]
            path += [via + t * (carry_end - via) for t in np.linspace(0.0, 1.0, 10)]
            world = np.concatenate([bowl + q for q in path]) @ rb.T + pb
            return clearance(world, boxes) >= self.carry_clearance_m

        fractions = np.linspace(0.0, 1.0, 21)
        best: tuple[float, np.ndarray, np.ndarray] | None = None
        for z in np.arange(grasp[2] + 0.05, grasp[2] + 0.2, 0.01):
            lift_end = np.array([*grasp[:2], z])

            def via_at(f: float, z: float = z) -> np.ndarray:
                return np.array([*(grasp[:2] + f * level), z])

            def length(f: float, z: float = z) -> float:
                return z - grasp[2] + f * span + float(np.linalg.norm(carry_end - via_at(f)))

            if best is not None and length(0.0) >= best[0]:
                break  # higher routes are longer still
            if not clear(lift_end, via_at(1.0)):
                continue
            # the shortest clear level move (longer ones are clear too): bisection on the grid
            lo, hi = -1, len(fractions) - 1
            while hi - lo > 1:
                mid = (lo + hi) // 2
                lo, hi = (lo, mid) if clear(lift_end, via_at(fractions[mid])) else (mid, hi)
            if best is None or length(fractions[hi]) < best[0]:
                best = (length(fractions[hi]), lift_end, via_at(fractions[hi]))
        if best is None:  # nothing clear found: high and level
            top = np.array([*grasp[:2], grasp[2] + 0.2])
            return top, np.array([*carry_end[:2], top[2]])
        return best[1], best[2]

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        if self._grasp is None:
            centre, tops, mids = bowl_rim(env, BOWL)
            rim, u, inset = self.choose_grasp(env, centre, tops, mids)
            self._grasp = rim - inset * u
            self.home_rot = top_down(yaw_to_fingers(u))
            grasp_above_bottom_m = float(rim[2] - (centre[2] - BOWL_BOTTOM_BELOW_ORIGIN_M))
            plate = env.body_pos_base(PLATE)
            offset = rim[:2] - centre[:2]  # where the bowl ends up in the closed hand
            self._place = np.array(
                [*(plate[:2] + offset), plate[2] + grasp_above_bottom_m + self.place_clearance_m]
            )
            self._carry_end = self._place + self.place_approach_m * UP
            self._lift_end, self._via = self.carry_route(env, self._grasp, rim, self._carry_end)
        g, place, carry_end, lift_end, via = (
            self._grasp,
            self._place,
            self._carry_end,
            self._lift_end,
            self._via,
        )
        above = g + self.approach_above_m * UP
        p = obs.ee_pos_base_m - self.bias_m

        def gate(ok: bool) -> float:
            # a never-reached hold until ``ok`` (judged on the observation), passed at once after
            return 1.0 if ok else HOLD_TOL_M

        aligned = np.linalg.norm(orientation_error(self.home_rot, obs.ee_rot_base)) < self.align_tol_rad
        fs = self.free_step_m
        return [
            # the descent starts only once the hand is turned and has settled above the grasp
            Waypoint(
                pos=above,
                step_m=fs,
                tol_m=gate(aligned and np.linalg.norm(p - above) < self.settle_tol_m),
                gripper=OPEN,
                name="above",
                max_steps=120,
            ),
            Waypoint(
                pos=g,
                step_m=0.006,
                tol_m=gate(np.linalg.norm(p - g) < self.grasp_tol_m),
                gripper=OPEN,
                name="descend",
                max_steps=30,
            ),
            Waypoint(pos=g, step_m=0.004, tol_m=HOLD_TOL_M, gripper=CLOSE, name="close", max_steps=10),
            # the carry starts only with the bowl's bottom above the drawer walls
            Waypoint(
                pos=lift_end,
                step_m=0.012,
                tol_m=gate(p[2] > lift_end[2] - 0.01),
                gripper=CLOSE,
                name="lift",
                max_steps=40,
            ),
            # the descent toward the plate starts only past the obstacles (the drawer's front panel)
            Waypoint(
                pos=via,
                step_m=fs,
                tol_m=gate(np.linalg.norm(p - via) < self.via_tol_m),
                gripper=CLOSE,
                name="level",
                max_steps=40,
            ),
            Waypoint(pos=carry_end, step_m=fs, tol_m=0.02, gripper=CLOSE, name="carry", max_steps=80),
            Waypoint(
                pos=place,
                step_m=0.008,
                tol_m=gate(np.linalg.norm(p - place) < 0.008),
                gripper=CLOSE,
                name="lower",
                max_steps=30,
            ),
            Waypoint(pos=place, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="release", max_steps=10),
            Waypoint(
                pos=place + 0.1 * UP, step_m=0.012, tol_m=0.01, gripper=OPEN, name="retreat", max_steps=40
            ),
        ]
