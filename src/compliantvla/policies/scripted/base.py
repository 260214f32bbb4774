"""Stand-in VLA: waypoints from privileged state, rolled out into open-loop EE-delta chunks, with
one seeded imperfection model shared by every task.

Why stand-ins: no VLA weights exist on our machines. A stand-in uses the simulator's state to decide
where to go, but speaks the VLA's action format (chunks of ``[dx,dy,dz,drx,dry,drz,gripper]``,
0.05 m / 0.5 rad per unit, relative to the current TCP pose) and is executed the same way.

The imperfection model (``Imperfections``), all scaled by one ``severity`` knob (0 = clean):

- lateral bias: a per-episode offset of every waypoint in the table plane, N(0, (1 cm * s)^2) per
  axis (VLA grasp and contact points are typically off by a centimetre);
- action noise: N(0, (0.03 * s)^2) on each translation component of every row (1.5 mm per step);
- depth overshoot into surfaces: at a contact waypoint (table, board, box face) every row
  commands 2 cm * s beyond the surface along its normal, on top of the policy's own press: a
  VLA misjudges depth from images and keeps commanding motion after contact, which a stiff
  controller turns into K * 2 cm of force (2000 N/m: 40 N) while a compliant one does not;
- open-loop chunks: a chunk of ``horizon`` (10) rows from one observation, executed for
  ``replan_steps`` (5) env steps before the next query (openpi's LIBERO setting);
- latency: each new chunk starts with the previous chunk's next ``round(2 * s)`` rows (the new
  inference arrives that many env steps late), its own rows shifted behind them.

The magnitudes at severity 1 are judgement, stated so they can be argued with: centimetre-scale
position and depth errors are what VLAs typically show in contact tasks; they are not fitted to
data. The headline of an evaluation is the robustness curve over severity, not one number.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from compliantvla.formats import POSITION_SCALE_M, ROTATION_SCALE_RAD, ActionChunk
from compliantvla.rotations import orientation_error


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
    ``surface_normal`` (unit, pointing into the surface) marks a contact waypoint: ``pos`` is on the
    surface and, once there, each row presses ``press_m`` (plus the depth misjudgment) into it.
    ``step_m`` is the largest move per env step. ``tol_m`` <= 0 makes a hold: the stand-in stays
    at ``pos`` for ``max_steps`` env steps (a gripper closing or opening).
    """

    pos: np.ndarray
    step_m: float = 0.015
    tol_m: float = 0.005
    gripper: float = 1.0
    surface_normal: np.ndarray | None = None
    press_m: float = 0.0
    name: str = ""
    max_steps: int = 60

    def passed_by(self, pred: np.ndarray, bias_m: np.ndarray) -> bool:
        """Within a chunk: the predicted position ``pred`` completes this free waypoint (half its
        tolerance). Holds (``tol_m`` <= 0) and contact waypoints are never passed this way: a hold
        whose position the prediction already sits on would otherwise last one row."""
        if self.tol_m <= 0 or self.surface_normal is not None:
            return False
        return bool(np.linalg.norm(pred - (self.pos + bias_m)) <= self.tol_m * 0.5)


@dataclass
class ScriptedPolicy:
    """Base class: subclasses implement ``plan(obs) -> list[Waypoint]`` for the current situation."""

    imperfections: Imperfections = field(default_factory=Imperfections)
    horizon: int = 10
    replan_steps: int = 5
    name: str = "scripted"
    needs_images: bool = False
    # in-process: the chunk executor calls it synchronously at each chunk boundary (deterministic)
    is_local: ClassVar[bool] = True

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

    def row(self, wp: Waypoint, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One row's move toward ``wp`` from the predicted position; returns (delta, next pred).

        Free waypoints: a straight move of at most ``step_m``. Contact waypoints (``surface_normal``
        set): the approach along the normal is at most ``step_m`` and the prediction stops at the
        surface (``pos``); once there, every row also presses ``press_m`` plus the depth
        misjudgment (``overshoot_m``) into it, as a VLA trained on pressing demonstrations does.
        A stiff controller turns that press into K * (press + overshoot) of steady force.
        """
        to = wp.pos + self.bias_m - pred
        if wp.surface_normal is None:
            dist = float(np.linalg.norm(to))
            delta = to * (wp.step_m / dist) if dist > wp.step_m else to
            return delta, pred + delta
        n = wp.surface_normal
        d_n = float(to @ n)
        tang = to - d_n * n
        t = float(np.linalg.norm(tang))
        if t > wp.step_m:
            tang = tang * (wp.step_m / t)
        approach = float(np.clip(d_n, -wp.step_m, wp.step_m))
        at_surface = d_n - approach <= 1e-4
        press = wp.press_m + self.imperfections.overshoot_m if at_surface else 0.0
        return tang + (approach + press) * n, pred + tang + approach * n

    # --- chunk generation ----------------------------------------------------------------------

    def infer(self, obs) -> ActionChunk:
        if self.home_rot is None:
            self.home_rot = obs.ee_rot_base.copy()
        waypoints = self.plan(obs)
        p = obs.ee_pos_base_m.copy()
        self.advance_stage(waypoints, p)
        rot_err = orientation_error(self.home_rot, obs.ee_rot_base)
        rows = []
        stage, pred = self.stage, p.copy()
        for _ in range(self.horizon):
            if stage >= len(waypoints):
                wp = waypoints[-1] if waypoints else Waypoint(pos=p, gripper=-1.0)
                rows.append(np.concatenate([np.zeros(3), np.zeros(3), [wp.gripper]]))
                continue
            wp = waypoints[stage]
            delta, pred = self.row(wp, pred)
            if wp.passed_by(pred, self.bias_m):
                stage += 1
            rot = np.clip(rot_err / ROTATION_SCALE_RAD, -0.2, 0.2)
            rows.append(np.concatenate([delta / POSITION_SCALE_M, rot, [wp.gripper]]))
        return self.finish_chunk(rows)

    def advance_stage(self, waypoints: list[Waypoint], pos: np.ndarray) -> None:
        """Skip the waypoints already reached from ``pos``, or tried for their ``max_steps``.

        Progress is judged on the stand-in's belief (biased waypoint, no overshoot).
        """
        while self.stage < len(waypoints):
            wp = waypoints[self.stage]
            reached = np.linalg.norm(pos - (wp.pos + self.bias_m)) <= wp.tol_m
            if not (reached or self.stage_steps >= wp.max_steps):
                return
            self.stage += 1
            self.stage_steps = 0

    def finish_chunk(self, rows: list[np.ndarray]) -> ActionChunk:
        """Apply the chunk-level imperfections (noise, clipping, latency) to planned rows."""
        actions = np.array(rows)
        if self.imperfections.noise_sigma:
            actions[:, :3] += self.rng.normal(0.0, self.imperfections.noise_sigma, (self.horizon, 3))
        actions[:, :6] = np.clip(actions[:, :6], -1.0, 1.0)
        lat = min(
            self.imperfections.latency, self.horizon, 0 if self._pending is None else len(self._pending)
        )
        if lat:
            # The new plan arrives ``lat`` steps late: the old chunk's next rows run first.
            actions = np.concatenate([self._pending[:lat], actions[: self.horizon - lat]])
        self._pending = actions[self.replan_steps :].copy() if self.replan_steps < self.horizon else None
        self.stage_steps += self.replan_steps
        return ActionChunk(actions, info={"stage": self.stage})
