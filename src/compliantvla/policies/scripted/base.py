"""Stand-in VLA: waypoints from privileged state, rolled out into open-loop EE-delta chunks, with
one seeded imperfection model shared by every task.

Why stand-ins: no VLA weights exist on our machines. A stand-in uses the simulator's state to decide
where to go, but speaks the VLA's action format (chunks of ``[dx,dy,dz,drx,dry,drz,gripper]``,
0.05 m / 0.5 rad per unit, relative to the current TCP pose) and is executed the same way.

The imperfection model (``Imperfections``), all scaled by one ``severity`` knob (0 = clean):

- lateral bias: a per-episode offset of every waypoint in the table plane, N(0, (1 cm * s)^2) per
  axis (VLA grasp and contact points are typically off by a centimetre);
- action noise: N(0, (0.03 * s)^2) on each translation component of every row (1.5 mm per step);
- depth overshoot into surfaces: a waypoint on a surface (table, board, box face) is commanded
  2 cm * s beyond it along the surface normal: a VLA misjudges depth from images and keeps
  commanding motion after contact, which a stiff controller turns into K * 2 cm of force;
- open-loop chunks: a chunk of ``horizon`` (10) rows from one observation, executed for
  ``replan_steps`` (5) env steps before the next query (openpi's LIBERO setting);
- latency: the first ``round(2 * s)`` rows of each new chunk continue the previous chunk (the
  new inference arrives that many env steps late).

The magnitudes at severity 1 are judgement, stated so they can be argued with: centimetre-scale
position and depth errors are what VLAs typically show in contact tasks; they are not fitted to
data. The headline of an evaluation is the robustness curve over severity, not one number.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from compliantvla.controller import orientation_error
from compliantvla.policies.base import POSITION_SCALE_M, ROTATION_SCALE_RAD, ActionChunk


@dataclass(frozen=True)
class Imperfections:
    """VLA-like errors at severity 1; each scales linearly with ``severity``."""

    severity: float = 1.0
    lateral_bias_m: float = 0.01
    action_noise: float = 0.03
    depth_overshoot_m: float = 0.02
    latency_steps: float = 2.0

    def __post_init__(self) -> None:
        if self.severity < 0:
            raise ValueError("severity must be >= 0")

    @property
    def bias_sigma_m(self) -> float:
        return self.lateral_bias_m * self.severity

    @property
    def noise_sigma(self) -> float:
        return self.action_noise * self.severity

    @property
    def overshoot_m(self) -> float:
        return self.depth_overshoot_m * self.severity

    @property
    def latency(self) -> int:
        return round(self.latency_steps * self.severity)


@dataclass
class Waypoint:
    """A target the stand-in moves to.

    ``pos`` is where the stand-in believes it should go (progress is judged against it);
    ``surface_normal`` (unit, pointing into the surface) marks a contact waypoint, which is
    commanded ``overshoot_m`` beyond ``pos``. ``step_m`` is the largest move per env step.
    """

    pos: np.ndarray
    step_m: float = 0.015
    tol_m: float = 0.005
    gripper: float = 1.0
    surface_normal: np.ndarray | None = None
    name: str = ""
    max_steps: int = 60


@dataclass
class ScriptedPolicy:
    """Base class: subclasses implement ``plan(obs) -> list[Waypoint]`` for the current situation."""

    imperfections: Imperfections = field(default_factory=Imperfections)
    horizon: int = 10
    replan_steps: int = 5
    name: str = "scripted"
    needs_images: bool = False

    def __post_init__(self) -> None:
        self.name = f"{self.name}(severity={self.imperfections.severity:g})"
        self.reset(0)

    def reset(self, seed: int) -> None:
        # Own stream, offset from the env's seed so policy noise is independent of the scene's.
        self.rng = np.random.default_rng([seed, 7919])
        imp = self.imperfections
        self.bias_m = (
            np.array([*self.rng.normal(0.0, imp.bias_sigma_m, 2), 0.0]) if imp.bias_sigma_m else np.zeros(3)
        )
        self._pending: np.ndarray | None = None
        self.stage = 0
        self.stage_steps = 0
        self.home_rot: np.ndarray | None = None

    # --- subclass API --------------------------------------------------------------------------

    def plan(self, obs) -> list[Waypoint]:  # pragma: no cover - abstract
        raise NotImplementedError

    def commanded(self, wp: Waypoint) -> np.ndarray:
        target = wp.pos + self.bias_m
        if wp.surface_normal is not None:
            target = target + self.imperfections.overshoot_m * wp.surface_normal
        return target

    # --- chunk generation ----------------------------------------------------------------------

    def infer(self, obs) -> ActionChunk:
        if self.home_rot is None:
            self.home_rot = obs.ee_rot_base.copy()
        waypoints = self.plan(obs)
        p = obs.ee_pos_base_m.copy()
        # Progress is judged on the stand-in's belief (biased waypoint, no overshoot).
        while self.stage < len(waypoints):
            wp = waypoints[self.stage]
            reached = np.linalg.norm(p - (wp.pos + self.bias_m)) <= wp.tol_m
            if reached or self.stage_steps >= wp.max_steps:
                self.stage += 1
                self.stage_steps = 0
                continue
            break
        rot_err = orientation_error(self.home_rot, obs.ee_rot_base)
        rows = []
        stage, pred = self.stage, p.copy()
        for _ in range(self.horizon):
            if stage >= len(waypoints):
                wp = waypoints[-1] if waypoints else Waypoint(pos=p, gripper=-1.0)
                rows.append(np.concatenate([np.zeros(3), np.zeros(3), [wp.gripper]]))
                continue
            wp = waypoints[stage]
            delta = self.commanded(wp) - pred
            dist = float(np.linalg.norm(delta))
            if dist > wp.step_m:
                delta *= wp.step_m / dist
            pred = pred + delta
            if np.linalg.norm(pred - (wp.pos + self.bias_m)) <= wp.tol_m * 0.5 and wp.surface_normal is None:
                stage += 1
            rot = np.clip(rot_err / ROTATION_SCALE_RAD, -0.2, 0.2)
            rows.append(np.concatenate([delta / POSITION_SCALE_M, rot, [wp.gripper]]))
        actions = np.array(rows)
        if self.imperfections.noise_sigma:
            actions[:, :3] += self.rng.normal(0.0, self.imperfections.noise_sigma, (self.horizon, 3))
        actions[:, :6] = np.clip(actions[:, :6], -1.0, 1.0)
        lat = min(self.imperfections.latency, self.horizon)
        if lat and self._pending is not None:
            actions[:lat] = self._pending[:lat]
        self._pending = actions[self.replan_steps :].copy() if self.replan_steps < self.horizon else None
        self.stage_steps += self.replan_steps
        return ActionChunk(actions, info={"stage": self.stage})
