"""A gymnasium env: any task, either stage, one action row per ``step``.

For a user's own policy (a VLA server client, a learned policy, a script) that wants to drive the
two-stage protocol itself::

    import compliantvla

    env = compliantvla.make("R2", stage="adaptor", coach="offline")
    obs, info = env.reset(seed=0)
    while True:
        row = my_policy(obs)  # (7,): dx dy dz drx dry drz gripper in [-1, 1] (formats.py)
        obs, reward, terminated, truncated, info = env.step(row)
        if terminated or truncated:
            break
    print(info["outcome"], info["force_violation_env"], info["force_violation_physics"])

``step`` runs exactly what ``compliantvla eval`` runs for one env step
(``evaluation.protocol.EpisodeStepper``): the benchmark's controller (stage ``baseline``) or the
coach, alpha and the 1 kHz VIC (stage ``adaptor``), both force monitors, the same end rules.

Observations (a ``spaces.Dict``): ``state`` (8,), the openpi/LIBERO proprioceptive vector (TCP
position, TCP axis-angle, finger positions); ``wrench`` (6,), the wrist force [N] and torque [Nm]
in the base frame; with ``images=True`` also ``wrist`` and ``overview`` (HxWx3 uint8, upright).
``info``: ``stiffness_n_per_m``, ``damping_ns_per_m``, ``alpha`` (x, y, z; the baseline's fixed
gains where it has them, NaN where it has none), ``phase`` (the coach's, "" in the baseline stage),
both force verdicts (``force_violation_env``: the decisive 20 Hz rule; ``force_violation_physics``:
the 1 kHz one) with their peaks, ``steps``, and ``outcome``/``reason`` once the episode ended.
Reward: 1.0 on the step that succeeds, else 0.0. Terminated: success, a decisive force violation,
the task's failure; truncated: the task's step limit.

Registered ids (``gymnasium.make``, after ``import compliantvla.gym_env``):
``compliantvla/<task>-<stage>-v0``, e.g. ``compliantvla/R2-adaptor-v0``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from compliantvla import tasks
from compliantvla.coach.factory import CoachSpec, build_coach
from compliantvla.evaluation.protocol import EpisodeStepper, ProtocolConfig
from compliantvla.formats import ACTION_DIM, STAGES, Outcome, Stage, check_choice, validate_actions

_NAN3 = np.full(3, np.nan)


class CompliantVLAEnv(gym.Env):
    """One task in one stage of the two-stage protocol, as a gymnasium env (module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str = "R2",
        stage: str = "adaptor",
        coach: str | CoachSpec = "offline",
        config: ProtocolConfig | None = None,
        images: bool = False,
        render_mode: str | None = None,
    ) -> None:
        check_choice("stage", stage, STAGES)
        tasks.task_entry(task)  # an unknown id raises naming the known ones, before any simulator loads
        if render_mode is not None:
            check_choice("render_mode", render_mode, tuple(self.metadata["render_modes"]))
        self.task_id = task
        self.stage = Stage(stage)
        self.coach_spec = coach
        self.config = config or ProtocolConfig()
        self.images = images
        self.render_mode = render_mode
        self._env = tasks.make_env(task, render=images or render_mode is not None)
        self._stepper: EpisodeStepper | None = None
        self._ended: tuple[Outcome, str] | None = None
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float64)
        obs_spaces: dict[str, spaces.Space] = {
            "state": spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float64),
            "wrench": spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64),
        }
        if images:
            self._env.reset(0)  # image sizes differ per backend: read them off one render
            for name, img in self._env.render().items():
                obs_spaces[name] = spaces.Box(0, 255, shape=img.shape, dtype=np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)

    @property
    def max_episode_steps(self) -> int:
        return self.config.max_env_steps or self._env.task.max_env_steps

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; the same seed gives the same initial state (and, in stage adaptor, the
        same coach). Without a seed one is drawn from the env's generator."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        coach = build_coach(self.coach_spec, self.task_id, seed) if self.stage == Stage.ADAPTOR else None
        self._stepper = EpisodeStepper(self._env, self.stage, coach, self.config)
        self._stepper.reset(seed)
        self._ended = None
        return self._observation(), self._info()

    def step(self, action: Any):
        """One env step of ``action`` (7,); see the module docstring for what comes back."""
        if self._stepper is None:
            raise RuntimeError("call reset() before step()")
        if self._ended is not None:
            raise RuntimeError(f"the episode ended ({self._ended[0].value}); call reset()")
        row = validate_actions(action)  # (1, 7), finite, or PolicyError saying what is wrong
        if row.shape[0] != 1:
            raise ValueError(f"step takes one action row of {ACTION_DIM}, got shape {np.shape(action)}")
        ep = self._stepper
        ep.step(row[0])
        self._ended = ep.verdict()
        terminated = self._ended is not None
        truncated = not terminated and ep.steps >= self.max_episode_steps
        if truncated:
            self._ended = (Outcome.TIMEOUT, f"no success within {self.max_episode_steps} env steps")
        reward = 1.0 if terminated and self._ended[0] == Outcome.SUCCESS else 0.0
        return self._observation(), reward, terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        """The overview camera (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        return self._env.render().get("overview")

    def close(self) -> None:
        self._env.close()

    # --- helpers ---------------------------------------------------------------------------

    def _observation(self) -> dict[str, np.ndarray]:
        o = self._env.observe(images=self.images)
        out = {"state": np.asarray(o.state, dtype=np.float64), "wrench": o.wrench_base_n.astype(np.float64)}
        if self.images:
            out.update(o.images)
        return out

    def _info(self) -> dict[str, Any]:
        ep = self._stepper
        assert ep is not None
        a = ep.adaptor
        if a is not None:
            k, d, alpha = a.k_final.copy(), a.gains.damping_ns_per_m.copy(), a.alpha.copy()
            phase = a.phase.value if a.phase else ""
        else:
            base = self._env.baseline_gains
            k = np.full(3, float(base.stiffness_n_per_m)) if base is not None else _NAN3.copy()
            d = np.full(3, float(base.damping_ns_per_m)) if base is not None else _NAN3.copy()
            alpha, phase = np.ones(3), ""
        info: dict[str, Any] = {
            "task": self.task_id,
            "stage": self.stage.value,
            "steps": ep.steps,
            "time_s": float(self._env.robot_state().time_s),
            "stiffness_n_per_m": k,
            "damping_ns_per_m": d,
            "alpha": alpha,
            "phase": phase,
            "force_violation_env": ep.env_monitor.tripped,
            "force_violation_physics": ep.physics_monitor.tripped,
            "peak_force_n": ep.env_monitor.peak_force_n.copy(),
            "peak_force_physics_n": ep.physics_monitor.peak_force_n.copy(),
        }
        if self._ended is not None:
            info["outcome"], info["reason"] = self._ended[0].value, self._ended[1]
        return info


def make(
    task: str = "R2", stage: str = "adaptor", coach: str | CoachSpec = "offline", **kwargs: Any
) -> CompliantVLAEnv:
    """``CompliantVLAEnv(task, stage, coach, **kwargs)``; see the module docstring."""
    return CompliantVLAEnv(task, stage, coach, **kwargs)


def _register() -> None:
    for task in tasks.TASK_IDS:
        for stage in STAGES:
            env_id = f"compliantvla/{task}-{stage}-v0"
            if env_id not in gym.registry:
                gym.register(
                    id=env_id,
                    entry_point="compliantvla.gym_env:CompliantVLAEnv",
                    kwargs={"task": task, "stage": stage},
                )


_register()
