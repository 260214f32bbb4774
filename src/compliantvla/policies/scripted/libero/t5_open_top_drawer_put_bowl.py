"""Stand-in for T5 (LIBERO goal #3): open the top drawer and put the bowl inside.

Success is LIBERO's ``In(akita_black_bowl_1, wooden_cabinet_1_top_region)`` alone: the bowl's
body origin (1.6 mm above its bottom) inside the region's box, which slides with the drawer
(half sizes 10 x 7.6 x 3 cm, its top at the drawer walls' top, 0.21 m).

The 300-step limit is the constraint, and turning the hand is what costs: the rotation command
(0.1 rad per row, about a quarter of it tracked) turns it ~0.025 rad per env step. So the hand
only ever pitches about the axis across the drawer (``pitched``), and as little as the two grasps
allow: (1) pitched ``bar_pitch_rad`` (approach 10 degrees below horizontal, fingers closing nearly
vertically on the handle bar ``wooden_cabinet_1_g18``) it goes to a stand-off in front of the bar
while it turns, goes in once turned, closes, pulls the drawer open along +y and lets go; (2) it
turns back to ``rim_pitch_rad`` (approach 30 degrees off vertical, toward the drawer, the hand
leaning away from it) on the way to the bowl and grasps the rim on its +y side, the fingers
closing across the flared wall; it slides the bowl out from under the open drawer's front if
needed, lifts its bottom clear of the drawer walls, carries it over the open part of the drawer
(between the carcass's front edge and the drawer's front panel) and lowers it in until its origin
is inside the region's box. About 80 + 60 degrees of turning; episodes end at ~200-230 env steps
(OSC) and ~240-265 (adaptor).

Measured pitfalls:

- the cabinet's top panel (z 0.213 m, its front edge where the closed drawer's face is) leaves a
  top-down hand (20 cm along its fingers) no room at the handle; at 70 degrees of pitch the upper
  finger still hit its edge (135 N), at 80 it clears it;
- the open drawer's front panel passes over the bowl's side; a top-down hand on the rim hit it
  (and pushed the drawer shut); pitched 30 degrees the hand leans away, but its far edge still
  reaches 9 cm toward the drawer at 13-15 cm height, hence the pull adapted to the bowl's place
  (``front_to_bowl_m``) and the slide before the lift;
- the opening must take the 10.7 cm rim (``min_pull_m``): in a narrower one the rim rests on
  the drawer's front panel or catches the carcass's top panel (both seen at a 9-10 cm opening);
- big turns swing the TCP by ~3-4 cm (OSC's hold between chunks); the turn ends before the hand
  closes in (``aligned``);
- the bowl slips and tilts in the one-rim grasp (more under the adaptor): carry and place use the
  bowl's offset from the TCP as it hangs, and the carry waits until the bowl is above the walls;
- a waypoint with ``tol_m`` = 0 can be skipped within a chunk (the prediction lands exactly on
  it), so holds use ``HOLD_TOL_M``; an unreached stand-off holds the hand short of it (the in-chunk
  prediction moves on at half its tolerance), so stand-offs count as reached within 2.5 cm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from compliantvla.policies.scripted.base import Waypoint
from compliantvla.policies.scripted.libero.common import (
    CLOSE,
    HOLD_TOL_M,
    OPEN,
    UP,
    LiberoScriptedPolicy,
    drawer_open_axis,
    env_of,
    rim_grasp_point,
    top_down,
)
from compliantvla.rotations import axis_angle_to_mat, orientation_error

HANDLE_GEOM = "wooden_cabinet_1_g18"
DRAWER_BODY = "wooden_cabinet_1_cabinet_top"
REGION_SITE = "wooden_cabinet_1_top_region"
CABINET_TOP_GEOM = "wooden_cabinet_1_g9"  # the carcass's top panel over the top drawer
FRONT_PANEL_GEOM = "wooden_cabinet_1_g11"  # the drawer's front panel (outer face)
BOWL = "akita_black_bowl_1"
BOWL_BOTTOM_BELOW_ORIGIN_M = 0.0016
BOWL_RIM_RADIUS_M = 0.0535
N_BAR_WAYPOINTS = 5  # pre, in, close, pull, let go: the hand pitched for the bar
HELD = 9  # index of the "slide" waypoint, the first with the bowl in the hand


def box_extent(env, geom: str, axis: np.ndarray) -> float:
    """The largest coordinate along the unit ``axis`` that a box geom reaches, base frame [m]."""
    m, d = env.model, env.data
    g = m.geom(geom).id
    half = np.abs(env.world_R_base.T @ d.geom_xmat[g].reshape(3, 3)) @ m.geom_size[g]
    return float(env.geom_pos_base(geom) @ axis + half @ np.abs(axis))


def site_box_half(env, site: str) -> np.ndarray:
    """Half sizes of a LIBERO region's box along the base axes (its ``in_box`` test) [m]."""
    m, d = env.model, env.data
    s = m.site(site).id
    return np.abs(env.world_R_base.T @ d.site_xmat[s].reshape(3, 3) @ m.site_size[s])


def pitched(axis: np.ndarray, pitch_rad: float) -> np.ndarray:
    """Top-down gripper, fingers opening along the horizontal ``axis``, pitched ``pitch_rad`` about
    the horizontal axis across it so that the approach tilts toward -``axis`` (pi/2: facing -axis,
    fingers one above the other, ``facing(-axis, 0)``)."""
    yaw = float(np.arctan2(axis[1], axis[0]) - np.pi / 2)
    k = np.cross(UP, axis)
    k /= np.linalg.norm(k)
    return axis_angle_to_mat(k, pitch_rad) @ top_down(yaw)


@dataclass
class OpenTopDrawerPutBowlPolicy(LiberoScriptedPolicy):
    name: str = "scripted-T5"
    bar_pitch_rad: float = np.deg2rad(80.0)  # approach 10 degrees below horizontal at the bar
    rim_pitch_rad: float = np.deg2rad(30.0)  # approach 30 degrees off vertical at the rim
    standoff_m: float = 0.05  # TCP in front of the bar while the hand turns
    grasp_depth_m: float = 0.0  # TCP this far behind the bar's centre when closing
    # drawer travel: at most ``max_pull_m`` (the stop is at 0.16 m: pulling into it reads > 30 N),
    # at least ``min_pull_m`` (the opening then takes the 10.7 cm rim), in between such that the
    # drawer's front stays ``front_to_bowl_m`` short of the bowl's centre: the hand, pitched at
    # the rim, reaches 9 cm toward the drawer at 13-15 cm height, under the drawer's bottom edge
    max_pull_m: float = 0.14
    min_pull_m: float = 0.128
    front_to_bowl_m: float = 0.017
    front_clear_m: float = 0.015  # the bowl slides out until its rim is this far clear of the drawer
    # a stand-off counts as reached this far off: the in-chunk prediction moves on to the next
    # waypoint at half of it, and an unreached stand-off would hold the hand short of it
    via_tol_m: float = 0.025
    turned_tol_rad: float = 0.3  # rotation error at which the hand moves on from a stand-off
    align_tol_rad: float = 0.12  # ... and at which it closes (on the bar, on the rim)
    close_steps: int = 10  # env steps the fingers get to close
    rim_standoff_m: float = 0.06  # stand-off from the rim grasp along the approach
    grip_below_rim_m: float = 0.008  # TCP below the rim's top edge (the fingertips 1.7 cm lower)
    carry_clearance_m: float = 0.015  # bowl bottom this far above the box's top (the walls')
    origin_below_box_top_m: float = 0.015  # lowered until the bowl's origin is this far inside

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._handle0: np.ndarray | None = None
        self._grasp: np.ndarray | None = None

    def plan(self, obs) -> list[Waypoint]:
        env = env_of(obs)
        bowl = env.body_pos_base(f"{BOWL}_main")
        if self._handle0 is None:
            self._axis = axis = drawer_open_axis(env, DRAWER_BODY)
            self._handle0 = env.geom_pos_base(HANDLE_GEOM).copy()
            self._carcass_front = box_extent(env, CABINET_TOP_GEOM, axis)
            room = float(bowl @ axis) - self.front_to_bowl_m - box_extent(env, FRONT_PANEL_GEOM, axis)
            self._pull_m = float(np.clip(room, self.min_pull_m, self.max_pull_m))
        axis, h0 = self._axis, self._handle0
        pitch = self.bar_pitch_rad if self.stage < N_BAR_WAYPOINTS else self.rim_pitch_rad
        self.home_rot = pitched(axis, pitch)
        approach = self.home_rot[:, 2]
        # the approach waypoints are not "reached" (tol HOLD_TOL_M) until the hand has turned this far:
        # the stand-offs while the last of the turn goes on; the bar / the rim itself
        rot_err = float(np.linalg.norm(orientation_error(self.home_rot, obs.ee_rot_base)))
        turned, aligned = rot_err < self.turned_tol_rad, rot_err < self.align_tol_rad

        if self._grasp is None or self.stage < HELD - 2:
            # the rim on the bowl's side toward the robot (+y); fingers close across the wall there
            rim, _ = rim_grasp_point(env, BOWL, axis)
            self._grasp = rim - self.grip_below_rim_m * UP
        grasp = self._grasp
        # TCP minus bowl origin: as planned until the bowl is held, then as it hangs (it slips
        # and tilts in a one-rim grasp, more under the compliant adaptor)
        held = obs.ee_pos_base_m - bowl if self.stage >= HELD else grasp - bowl

        # where the bowl goes: centred in x on the drawer; along the axis midway between the
        # carcass's front edge and the inner face of the drawer's front panel (live), but at least
        # a rim radius in front of the carcass: the opening is shorter than the rim is wide, and
        # the rim may hang over the drawer's front panel (top 0.210 m), not under the carcass's
        # top panel (0.213 m)
        region = env.site_pos_base(REGION_SITE)
        half = site_box_half(env, REGION_SITE)
        inner_front = float(region @ axis + half @ np.abs(axis))
        along = max(
            0.5 * (self._carcass_front + inner_front), self._carcass_front + BOWL_RIM_RADIUS_M + 0.003
        )
        spot = region[:2] + (along - float(region @ axis)) * axis[:2]
        box_top = float(region[2] + half[2])
        carry_z = box_top + self.carry_clearance_m + BOWL_BOTTOM_BELOW_ORIGIN_M + float(held[2])
        # the carry starts only once the bowl's bottom is above the walls (tol HOLD_TOL_M until then)
        lifted = bowl[2] - BOWL_BOTTOM_BELOW_ORIGIN_M > box_top + 0.01
        # the bowl's origin just inside the box: the rim stays above both panels
        place = np.array([*(spot + held[:2]), box_top - self.origin_below_box_top_m + float(held[2])])

        # the open drawer reaches over the bowl's side (the handle too where it overlaps in x):
        # the bowl slides out toward the robot before it rises
        front = box_extent(env, FRONT_PANEL_GEOM, axis)
        handle = env.geom_pos_base(HANDLE_GEOM)
        across = np.cross(UP, axis)
        if (
            abs(float((bowl - handle) @ across))
            < box_extent(env, HANDLE_GEOM, across) - float(handle @ across) + BOWL_RIM_RADIUS_M
        ):
            front = box_extent(env, HANDLE_GEOM, axis)
        if self.stage < HELD:
            self._slide_m = max(0.0, front + self.front_clear_m - (float(bowl @ axis) - BOWL_RIM_RADIUS_M))

        bar = h0 - self.grasp_depth_m * axis
        pull_end = bar + self._pull_m * axis
        back = pull_end + 0.05 * axis + 0.03 * UP
        return [
            Waypoint(
                pos=h0 + self.standoff_m * axis,
                step_m=0.016,
                tol_m=self.via_tol_m if turned else HOLD_TOL_M,
                gripper=OPEN,
                name="pre",
                max_steps=70,
            ),
            Waypoint(
                pos=bar,
                step_m=0.008,
                tol_m=0.008 if aligned else HOLD_TOL_M,
                gripper=OPEN,
                name="in",
                max_steps=25,
            ),
            Waypoint(
                pos=bar,
                step_m=0.004,
                tol_m=HOLD_TOL_M,
                gripper=CLOSE,
                name="close",
                max_steps=self.close_steps,
            ),
            Waypoint(pos=pull_end, step_m=0.012, tol_m=0.01, gripper=CLOSE, name="pull", max_steps=40),
            Waypoint(pos=pull_end, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="let go", max_steps=5),
            Waypoint(pos=back, step_m=0.012, tol_m=0.015, gripper=OPEN, name="back off", max_steps=15),
            Waypoint(
                pos=grasp - self.rim_standoff_m * approach,
                step_m=0.016,
                tol_m=self.via_tol_m if turned else HOLD_TOL_M,
                gripper=OPEN,
                name="above bowl",
                max_steps=70,
            ),
            Waypoint(
                pos=grasp,
                step_m=0.008,
                tol_m=0.005 if aligned else HOLD_TOL_M,
                gripper=OPEN,
                name="descend",
                max_steps=25,
            ),
            Waypoint(
                pos=grasp,
                step_m=0.004,
                tol_m=HOLD_TOL_M,
                gripper=CLOSE,
                name="grip",
                max_steps=self.close_steps,
            ),
            Waypoint(
                pos=grasp + self._slide_m * axis + 0.01 * UP,
                step_m=0.012,
                tol_m=0.01,
                gripper=CLOSE,
                name="slide",
                max_steps=20,
            ),
            Waypoint(
                pos=np.array([*(grasp + self._slide_m * axis)[:2], carry_z]),
                step_m=0.017,
                tol_m=0.03 if lifted else HOLD_TOL_M,
                gripper=CLOSE,
                name="lift",
                max_steps=60,
            ),
            Waypoint(
                pos=np.array([*place[:2], carry_z]),
                step_m=0.016,
                tol_m=0.02,
                gripper=CLOSE,
                name="carry",
                max_steps=40,
            ),
            Waypoint(pos=place, step_m=0.006, tol_m=0.006, gripper=CLOSE, name="lower", max_steps=30),
            Waypoint(pos=place, step_m=0.004, tol_m=HOLD_TOL_M, gripper=OPEN, name="release", max_steps=10),
            Waypoint(
                pos=place + 0.1 * UP, step_m=0.012, tol_m=0.01, gripper=OPEN, name="retreat", max_steps=40
            ),
        ]
