"""The two-stage protocol: one episode of a policy with the benchmark's controller or the adaptor.

Stage ``baseline``: each action row is executed by the env's own controller (``step_baseline``).
Stage ``adaptor``: the same rows become targets for the adaptor's VIC, which runs at every physics
tick. Both stages share the seed (so the initial state), the policy and the safety criterion:
|F| > 30 N on any axis, 3 consecutive samples at the env step rate => ``force_violation``; the
physics-rate (1 kHz) verdict is recorded beside it (``force_violation_physics``).

Outcomes: ``success``, ``force_violation``, ``timeout``, ``error`` (a policy, coach-independent
runtime or input failure; the reason is recorded) and ``task_failure`` (the task's own failure
rule, e.g. the box tipped).

Graceful end: when the policy is lost mid-episode (a dropped server, a bad reply), the arm is not
left where the last row sent it. For ``hold_on_error_s`` (0.5 s) both stages step zero-motion rows
(the gripper as last commanded): the baseline's own controller, or the adaptor's VIC with its
current compliance, holds the pose and brakes the arm; the force monitors keep judging. The
trace marks these steps (``hold``), the record says how fast the TCP moved when the policy was lost
and when the hold ended (``hold_start_speed_m_per_s``, ``hold_end_speed_m_per_s``); the outcome is
``error`` with the policy's reason.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import Coach, CoachInput
from compliantvla.envs.base import Env
from compliantvla.formats import (
    OUTCOMES,
    STAGES,
    VIOLATION_RATES,
    ImpedanceRange,
    Outcome,
    PolicyError,
    RobotState,
    Stage,
    check_choice,
)
from compliantvla.policies.base import Policy
from compliantvla.policies.chunking import ChunkExecutor, ChunkingConfig
from compliantvla.rotations import mat_to_rotvec
from compliantvla.safety import ForceMonitor

__all__ = [
    "OUTCOMES",
    "STAGES",
    "EpisodeRecording",
    "EpisodeStepper",
    "FrameInfo",
    "FrameSink",
    "ProtocolConfig",
    "TickLog",
    "run_episode",
    "stiffness_by_phase",
]

N_ARM_JOINTS = 7  # every backend's arm (Franka Panda / FR3) has 7 joints


@dataclass(frozen=True)
class ProtocolConfig:
    """Episode-level knobs shared by both stages."""

    force_limit_n: float = 30.0
    consecutive_violations: int = 3
    # formats.VIOLATION_RATES: "env" (default, the env step rate) or "physics" (every tick)
    violation_rate: str = "env"
    replan_steps: int = 5
    # chunk execution (policies/chunking.py): None = replan_steps; 0 = synchronous. In-process
    # policies (is_local) always run synchronously.
    lookahead_steps: int | None = None
    blend_steps: int = 0  # rows over which an old chunk cross-fades into the next one
    max_env_steps: int | None = None  # None: the task's limit
    frame_every_steps: int = 0  # >0: keep camera frames every k env steps (episode recordings)
    # Pace env steps at wall-clock time (episode time = wall time), as on a robot: a VLM coach or a
    # remote policy then has its real latency in episode time. Off: the sim runs as fast as it can.
    realtime: bool = False
    coach_lockstep_s: float = 0.5  # see AdaptorConfig.coach_lockstep_s; unused with realtime
    adaptor: AdaptorConfig = field(default_factory=AdaptorConfig)
    # (min, max) [N/m]: the coach's impedance range instead of the task's (e.g. the paper's
    # real-world ranges, R1 800-1000, R2 400-600); None: the task's
    impedance_range_n_per_m: tuple[float, float] | None = None
    # after the policy is lost mid-episode: zero-motion rows for this long before the episode ends
    hold_on_error_s: float = 0.5

    def __post_init__(self) -> None:
        check_choice("ProtocolConfig.violation_rate", self.violation_rate, VIOLATION_RATES)
        if not (self.hold_on_error_s >= 0.0):
            raise ValueError(f"ProtocolConfig.hold_on_error_s must be >= 0 s, got {self.hold_on_error_s}")


def _trace_buffers(n: int) -> dict[str, Any]:
    return {
        "time_s": np.zeros(n),
        "wrench_n": np.zeros((n, 6)),
        "stiffness_n_per_m": np.zeros((n, 3)),
        "damping_ns_per_m": np.zeros((n, 3)),
        "alpha": np.ones((n, 3)),
        "ee_pos_m": np.zeros((n, 3)),
        "ee_rotvec_rad": np.zeros((n, 3)),  # TCP orientation, axis-angle in the base frame
        "target_pos_m": np.zeros((n, 3)),
        "gripper": np.zeros(n),
        "phase": np.array([""] * n, dtype=object),
        # adaptor internals (zeros in the baseline stage)
        "coach_stiffness_n_per_m": np.zeros((n, 3)),  # the coach's advice, clamped
        "filtered_stiffness_n_per_m": np.zeros((n, 3)),  # after the gain filter, before alpha/scale
        "rot_stiffness_nm_per_rad": np.zeros((n, 3)),
        "rot_damping_nms_per_rad": np.zeros((n, 3)),
        "effective_mass_kg": np.zeros((n, 6)),  # diag(Lambda): kg, kg m^2
        "tank_energy_j": np.zeros(n),
        "speed_bound_m_per_s": np.full(n, np.inf),  # approach limiter's bound (inf: none)
        "proximity_gap_m": np.full(n, np.inf),  # the proximity sensor's shortest gap (inf: none)
        "lead_bound_m": np.zeros((n, 3)),
        "in_contact": np.zeros(n, dtype=bool),
        "hold": np.zeros(n, dtype=bool),  # a zero-motion step after the policy was lost
        # what the arm was told and did (both stages)
        "action": np.zeros((n, 7)),  # the row applied this env step [dx dy dz drx dry drz gripper]
        "joint_pos_rad": np.zeros((n, N_ARM_JOINTS)),  # after the step
        # the last tick's commanded joint torques (TORQUE_SOURCES says what per backend and stage;
        # NaN where the backend does not expose them)
        "joint_torque_nm": np.full((n, N_ARM_JOINTS), np.nan),
    }


def _record_step(
    tr: dict[str, Any],
    i: int,
    s: RobotState,
    action: np.ndarray,
    adaptor,
    base_k,
    torque_nm: np.ndarray | None = None,
) -> None:
    """Write env step ``i`` into the trace buffers."""
    tr["time_s"][i] = s.time_s
    tr["action"][i] = action[:7]
    tr["joint_pos_rad"][i] = s.q_rad[:N_ARM_JOINTS]
    if torque_nm is not None:
        tr["joint_torque_nm"][i] = torque_nm[:N_ARM_JOINTS]
    tr["wrench_n"][i] = s.wrench_base_n
    tr["ee_pos_m"][i] = s.tcp_pos_base_m
    tr["ee_rotvec_rad"][i] = mat_to_rotvec(s.tcp_rot_base)
    tr["gripper"][i] = float(action[6])
    if adaptor is not None:
        tr["stiffness_n_per_m"][i] = adaptor.k_final
        tr["damping_ns_per_m"][i] = adaptor.gains.damping_ns_per_m
        tr["alpha"][i] = adaptor.alpha
        tr["target_pos_m"][i] = adaptor.target_pos_base_m
        tr["phase"][i] = adaptor.phase.value if adaptor.phase else ""
        tr["coach_stiffness_n_per_m"][i] = adaptor.coach_stiffness_n_per_m
        tr["filtered_stiffness_n_per_m"][i] = adaptor.filtered_stiffness_n_per_m
        tr["rot_stiffness_nm_per_rad"][i] = adaptor.gains.rot_stiffness_nm_per_rad
        tr["rot_damping_nms_per_rad"][i] = adaptor.gains.rot_damping_nms_per_rad
        tr["effective_mass_kg"][i] = adaptor.m_eff
        tr["tank_energy_j"][i] = adaptor.tank.energy_j
        tr["speed_bound_m_per_s"][i] = adaptor.approach.speed_bound_m_per_s
        tr["proximity_gap_m"][i] = adaptor.approach.gap_m
        tr["lead_bound_m"][i] = adaptor.target.lead_bound_m
        tr["in_contact"][i] = adaptor.in_contact
    elif base_k is not None:
        tr["stiffness_n_per_m"][i] = base_k.stiffness_n_per_m
        tr["damping_ns_per_m"][i] = base_k.damping_ns_per_m
        tr["target_pos_m"][i] = s.tcp_pos_base_m


def _tcp_speed_m_per_s(s: RobotState) -> float:
    return float(np.linalg.norm(s.jac_base[:3] @ s.dq_rad_per_s))


# What the trace's ``joint_torque_nm`` holds, by (backend, stage): always the last physics tick of
# the env step. The adaptor stage records its VIC's output on every backend; the baseline stage
# reads the benchmark controller's torques where the simulator holds them in its actuator controls.
TORQUE_SOURCES: dict[tuple[str, str], str] = {
    ("mujoco", "baseline"): "the baseline Cartesian impedance's joint torques (MuJoCo data.ctrl)",
    ("libero", "baseline"): "robosuite OSC_POSE's joint torques (MuJoCo data.ctrl of the arm actuators)",
    ("maniskill", "baseline"): "none: pd_ee_delta_pose's joint PD runs inside SAPIEN (NaN)",
}
ADAPTOR_TORQUE_SOURCE = "the adaptor VIC's joint torques (Adaptor.tick's output, before the actuator clamp)"


def torque_source(backend: str, stage: str) -> str:
    """What ``joint_torque_nm`` in a trace of ``backend`` and ``stage`` holds (``TORQUE_SOURCES``)."""
    if stage == Stage.ADAPTOR:
        return ADAPTOR_TORQUE_SOURCE
    return TORQUE_SOURCES.get((backend, stage), "none (NaN)")


def _baseline_torque_nm(env: Env) -> np.ndarray | None:
    """The baseline controller's last commanded arm torques [Nm], or None where the env does not
    hold them: MuJoCo backends keep them in ``data.ctrl`` (LIBERO at its arm actuators' indices);
    ManiSkill's joint PD runs inside the physics engine and exposes none."""
    ctrl = getattr(getattr(env, "data", None), "ctrl", None)
    if ctrl is None:
        return None
    idx = getattr(env, "_arm_act", slice(0, N_ARM_JOINTS))
    out = np.asarray(ctrl[idx], dtype=np.float64)
    return out if out.shape == (N_ARM_JOINTS,) else None


class TickLog:
    """Physics-rate samples of one episode (``--tick-log``): the wrench the 1 kHz force monitor saw,
    alpha and the applied translational stiffness K, one row per physics tick, float32 (half the
    size; the 1 kHz verdict recomputed from these rows is the record's unless a sample lies within
    float32 rounding, ~2e-6 N at 30 N, of the limit)."""

    def __init__(self) -> None:
        self._blocks: dict[str, list[np.ndarray]] = {"wrench_n": [], "alpha": [], "stiffness_n_per_m": []}

    def add_block(self, wrench_n: np.ndarray, alpha: np.ndarray, stiffness_n_per_m: np.ndarray) -> None:
        """One env step's ticks: (ticks, 6) wrenches, (ticks, 3) alpha and (ticks, 3) K [N/m]."""
        self._blocks["wrench_n"].append(np.asarray(wrench_n, dtype=np.float32))
        self._blocks["alpha"].append(np.asarray(alpha, dtype=np.float32))
        self._blocks["stiffness_n_per_m"].append(np.asarray(stiffness_n_per_m, dtype=np.float32))

    @property
    def ticks(self) -> int:
        """Physics ticks logged so far."""
        return sum(len(b) for b in self._blocks["wrench_n"])

    def arrays(self) -> dict[str, np.ndarray]:
        """The log as arrays of shape (ticks, 6) / (ticks, 3), float32."""
        return {
            k: np.concatenate(v) if v else np.zeros((0, 6 if k == "wrench_n" else 3), np.float32)
            for k, v in self._blocks.items()
        }


@dataclass(frozen=True)
class FrameInfo:
    """What a video frame's overlay shows of its env step."""

    time_s: float
    wrench_n: np.ndarray  # (6,) [N, Nm]
    stiffness_n_per_m: np.ndarray  # (3,) applied K
    phase: str
    hold: bool  # a zero-motion step after the policy was lost
    # every trace field at this env step (``_trace_buffers``' keys: D, alpha, EE and target pose,
    # action, ...) for a recorder that logs more than the overlay (``evaluation/rerun_log.py``)
    row: dict[str, Any] = field(default_factory=dict)


class FrameSink(Protocol):
    """Where ``run_episode`` sends both camera images of every env step (``evaluation/video.py``'s
    ``EpisodeVideo``), with the step's ``FrameInfo`` for an overlay."""

    def add_frame(self, images: dict[str, np.ndarray], info: FrameInfo) -> None: ...


@dataclass
class EpisodeRecording:
    """What an episode keeps beyond its record and env-rate trace; none of it changes the episode.

    ``tick_log``: keep the physics-rate samples (``TickLog``); ``run_episode`` puts its arrays in
    ``ticks``. ``video``: gets both camera images after every ``video_every_steps``-th env step
    (the env must render; rendering both cameras is what a video costs).
    """

    tick_log: bool = False
    video: FrameSink | None = None
    video_every_steps: int = 1
    ticks: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.video_every_steps < 1:
            raise ValueError(f"video_every_steps must be >= 1, got {self.video_every_steps}")


class EpisodeStepper:
    """One episode of one stage, an env step at a time: the loop ``run_episode`` and the gymnasium
    env (``compliantvla.gym_env``) share, so a user stepping rows by hand runs the production path.

    ``reset(seed)`` starts the episode (the env, both force monitors, the adaptor in stage adaptor);
    ``step(row)`` executes one action row (the baseline controller's env step, or the adaptor's
    ticks with the 1 kHz monitor fed every tick) and feeds the env-rate monitor; ``verdict()`` says
    whether the episode ended and how (force violation by the decisive rate, success, task failure).
    """

    def __init__(
        self, env: Env, stage: str, coach: Coach | None = None, config: ProtocolConfig | None = None
    ):
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {STAGES}")
        self.env = env
        self.stage = Stage(stage)
        self.coach = coach
        self.config = cfg = config or ProtocolConfig()
        task = env.task
        if cfg.impedance_range_n_per_m is not None:
            task = replace(task, impedance_range=ImpedanceRange(*cfg.impedance_range_n_per_m))
        self.task = task
        self.max_steps = cfg.max_env_steps or task.max_env_steps
        self.env_monitor = ForceMonitor(cfg.force_limit_n, cfg.consecutive_violations)
        self.physics_monitor = ForceMonitor(cfg.force_limit_n, cfg.consecutive_violations)
        # validated: "env" otherwise
        self.decisive = self.physics_monitor if cfg.violation_rate == "physics" else self.env_monitor
        self.adaptor: Adaptor | None = None
        self.steps = 0
        # the last tick's commanded joint torques [Nm] (TORQUE_SOURCES); None: not exposed
        self.last_torque_nm: np.ndarray | None = None
        self.tick_log: TickLog | None = None  # set: every physics tick of the steps that follow is logged

    def coach_input(self) -> CoachInput:
        """What the coach sees now (images only for a coach request that is due)."""
        env, task, adaptor = self.env, self.task, self.adaptor
        s = env.robot_state()
        # images only for a coach request that is due now: the fallback coach (polled every env step
        # while the coach is silent) never needs them, so they are rendered at the coach's rate
        render = adaptor is not None and adaptor.coach.needs_images and adaptor.runner.due(s.time_s)
        return CoachInput(
            time_s=s.time_s,
            instruction=task.instruction,
            wrench_base_n=s.wrench_base_n.copy(),
            ee_velocity_m_per_s=(s.jac_base[:3] @ s.dq_rad_per_s),
            gripper_closed=bool(adaptor.gripper > 0) if adaptor else False,
            commanded_motion_m=adaptor.commanded_motion_m.copy() if adaptor else np.zeros(3),
            impedance_range=task.impedance_range,
            images=env.render() if render else {},
            extra={"motion_axis_role": task.motion_axis_role, "task_id": task.task_id},
        )

    def reset(self, seed: int) -> None:
        """Start the episode ``seed``: the env, both monitors and (stage adaptor) the adaptor."""
        cfg, env = self.config, self.env
        env.reset(seed)
        self.env_monitor.reset()
        self.physics_monitor.reset()
        self.steps = 0
        self.adaptor = None
        self.last_torque_nm = None
        if self.stage == Stage.ADAPTOR:
            adaptor_cfg = cfg.adaptor.for_task(self.task)
            if not cfg.realtime:  # the sim is paused between env steps: offline coaches run in lockstep
                adaptor_cfg = replace(adaptor_cfg, coach_lockstep_s=cfg.coach_lockstep_s)
            self.adaptor = Adaptor(self.coach, self.task.impedance_range, adaptor_cfg)
            self.adaptor.reset(env.robot_state(), self.coach_input)

    def step(self, action: np.ndarray) -> RobotState:
        """Execute one action row (7,) for one env step; returns the robot state after it."""
        env, adaptor, log = self.env, self.adaptor, self.tick_log
        if adaptor is None:
            wrenches = env.step_baseline(action)
            self.physics_monitor.update_many(wrenches)
            self.last_torque_nm = _baseline_torque_nm(env)
            if log is not None:  # fixed gains: alpha 1, K the baseline's (NaN where it has none)
                n = len(wrenches)
                gains = env.baseline_gains
                k = np.nan if gains is None else gains.stiffness_n_per_m
                log.add_block(wrenches, np.ones((n, 3)), np.full((n, 3), k))
        else:
            s = env.robot_state()
            adaptor.on_env_step(s.time_s, self.coach_input)
            adaptor.set_action(s, action)
            phys_mon = self.physics_monitor
            n = self.task.ticks_per_step
            if log is not None:
                w_log, a_log, k_log = np.empty((n, 6)), np.empty((n, 3)), np.empty((n, 3))
            tau = None
            first = 0
            # MuJoCo scenes run the ticks in compiled calls where they can (the same ticks, in
            # order). Looked up on the type: a wrapper that delegates attributes (a fault drill, a
            # user's sensor model) keeps its own robot_state / apply / tick, one call per tick.
            fused = getattr(type(env), "run_adaptor_ticks", None)
            if fused is not None and log is None:
                first, tau = fused(env, adaptor, phys_mon, n)
            for i in range(first, n):
                s = env.robot_state()
                phys_mon.update(s.wrench_base_n)
                # the wrist proximity sensor, read when the approach limiter asks (inf: none)
                dirs = adaptor.proximity_directions(s)
                if dirs is not None:
                    adaptor.set_proximity(env.proximity_m(dirs), dirs, s.time_s)
                tau = adaptor.tick(s)
                if log is not None:  # the sample the 1 kHz monitor judged, and the gains it produced
                    w_log[i], a_log[i], k_log[i] = s.wrench_base_n, adaptor.alpha, adaptor.k_final
                env.apply(tau, adaptor.gripper)
                env.tick()
            env.end_step()
            self.last_torque_nm = None if tau is None else np.array(tau, dtype=np.float64)
            if log is not None:
                log.add_block(w_log, a_log, k_log)
        self.steps += 1
        s = env.robot_state()
        self.env_monitor.update(s.wrench_base_n)
        return s

    def verdict(self) -> tuple[Outcome, str] | None:
        """How the episode ended after the last step (None: it goes on; the step limit is the
        caller's): a decisive force violation, success, or the task's own failure."""
        cfg = self.config
        if self.decisive.tripped:
            return (
                Outcome.FORCE_VIOLATION,
                f"|F| > {cfg.force_limit_n:.0f} N for {cfg.consecutive_violations} consecutive samples",
            )
        if self.env.success():
            return Outcome.SUCCESS, ""
        fail = self.env.failure()
        if fail:
            return Outcome.TASK_FAILURE, fail
        return None


def run_episode(
    env: Env,
    policy: Policy,
    stage: str,
    seed: int,
    coach: Coach | None = None,
    config: ProtocolConfig | None = None,
    recording: EpisodeRecording | None = None,
) -> tuple[dict, dict, dict]:
    """Run one episode. Returns (record, trace, frames).

    ``record`` is the per-episode results row; ``trace`` holds env-rate time series (see
    ``_trace_buffers``) and ``episode_config_json`` (``episode_config``: what recomputes its
    verdicts and gains); ``frames`` the camera images kept every ``frame_every_steps`` steps.
    ``recording``: the tick log and the video frames, when asked (``EpisodeRecording``).
    """
    ep = EpisodeStepper(env, stage, coach, config)
    video = recording.video if recording is not None else None
    video_every = recording.video_every_steps if recording is not None else 1
    if recording is not None and recording.tick_log:
        ep.tick_log = TickLog()
    cfg, task, max_steps = ep.config, ep.task, ep.max_steps
    hold_steps_max = round(cfg.hold_on_error_s * task.control_hz)
    trace = _trace_buffers(max_steps + hold_steps_max)
    frames: dict[str, list] = {"time_s": [], "wrist": [], "overview": []}
    wall0 = time.perf_counter()

    ep.reset(seed)
    env_mon, phys_mon, adaptor = ep.env_monitor, ep.physics_monitor, ep.adaptor
    executor = ChunkExecutor(
        policy,
        ChunkingConfig(
            replan_steps=cfg.replan_steps, lookahead_steps=cfg.lookahead_steps, blend_steps=cfg.blend_steps
        ),
    )
    needs_images = bool(getattr(policy, "needs_images", False))
    base_k = env.baseline_gains
    outcome, reason = Outcome.TIMEOUT, f"no success within {max_steps} env steps"
    steps = hold_steps = 0
    lost: BaseException | None = None
    last_action = np.zeros(7)
    hold_start_speed = hold_end_speed = None
    hold_error = ""

    def observe() -> Any:
        return env.observe(images=needs_images)

    def keep_images(i: int, s: RobotState, frames_too: bool = True) -> None:
        """Camera images after env step ``i``: for frames.npz every ``frame_every_steps`` steps
        (``frames_too``), and for the video every step (rendered once when both want them)."""
        for_frames = frames_too and bool(cfg.frame_every_steps) and i % cfg.frame_every_steps == 0
        for_video = video is not None and i % video_every == 0
        if not (for_frames or for_video):
            return
        imgs = env.render()
        if not imgs:
            return
        if for_frames:
            frames["time_s"].append(s.time_s)
            frames["wrist"].append(imgs["wrist"])
            frames["overview"].append(imgs["overview"])
        if for_video:
            info = FrameInfo(
                s.time_s,
                trace["wrench_n"][i],
                trace["stiffness_n_per_m"][i],
                str(trace["phase"][i]),
                bool(trace["hold"][i]),
                row={k: v[i] for k, v in trace.items()},
            )
            video.add_frame(imgs, info)

    try:
        executor.start(seed)  # policy.reset(seed); a server that is not up ends the episode as error
        pace_t0 = time.perf_counter()
        step_period_s = 1.0 / task.control_hz
        for step in range(max_steps):
            if cfg.realtime:
                lag = pace_t0 + step * step_period_s - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
            try:
                action = executor.next_action(observe)
            except Exception as err:  # the policy is lost: hold the arm before the episode ends
                lost = err
                break
            s = ep.step(action)
            steps = step + 1
            last_action = action
            _record_step(trace, step, s, action, adaptor, base_k, ep.last_torque_nm)
            keep_images(step, s)
            ended = ep.verdict()
            if ended is not None:
                outcome, reason = ended
                break
        if lost is not None:
            hold_start_speed = _tcp_speed_m_per_s(env.robot_state())
            if steps:  # a policy lost before the first row left the arm at rest: nothing to hold
                row = np.zeros(7)
                row[6] = last_action[6]
                try:
                    for i in range(steps, steps + hold_steps_max):
                        if cfg.realtime:
                            lag = pace_t0 + i * step_period_s - time.perf_counter()
                            if lag > 0:
                                time.sleep(lag)
                        s = ep.step(row)
                        _record_step(trace, i, s, row, adaptor, base_k, ep.last_torque_nm)
                        trace["hold"][i] = True
                        if video is not None:  # frames.npz never held hold steps: video only
                            keep_images(i, s, frames_too=False)
                        hold_steps += 1
                except Exception as err:  # the policy's reason stays first; the hold's is added
                    hold_error = f"; the hold ended after {hold_steps} steps: {type(err).__name__}: {err}"
            hold_end_speed = _tcp_speed_m_per_s(env.robot_state())
            raise lost
    except PolicyError as err:
        outcome, reason = Outcome.ERROR, f"policy: {err}{hold_error}"
    except Exception as err:  # a run never crashes the evaluation; the reason is recorded
        outcome, reason = Outcome.ERROR, f"{type(err).__name__}: {err}{hold_error}"
    finally:
        chunk_stats = executor.summary(steps)  # before close(): that may wait for a late reply
        executor.close()
        if adaptor is not None:  # a coach request still out is counted, not lost
            adaptor.runner.finish(env.robot_state().time_s)

    for key, val in trace.items():
        trace[key] = val[: steps + hold_steps]
    if ep.tick_log is not None:
        recording.ticks = ep.tick_log.arrays()
    # a 0-d string: the trace file alone recomputes its verdicts and gains (readers skip it)
    trace["episode_config_json"] = np.asarray(json.dumps(episode_config(ep, env)))
    record = {
        "task": task.task_id,
        "stage": stage,
        "seed": int(seed),
        "outcome": outcome.value,  # a plain str in the record
        "reason": reason,
        "peak_force_n": env_mon.peak_force_n.tolist(),
        "peak_force_physics_n": phys_mon.peak_force_n.tolist(),
        "violation_samples": env_mon.violation_samples,
        "violation_samples_physics": phys_mon.violation_samples,
        "force_violation_physics": phys_mon.tripped,
        "force_violation_env": env_mon.tripped,
        "violation_rate": cfg.violation_rate,
        "invalid_force_samples": env_mon.invalid_samples,
        "mean_contact_force_n": env_mon.mean_contact_force_n,
        "steps": steps,
        "time_to_success_s": float(trace["time_s"][-1]) if outcome is Outcome.SUCCESS and steps else None,
        "wall_s": time.perf_counter() - wall0,
        "policy": getattr(policy, "name", type(policy).__name__),
        # what drove the episode's gains: the coach, or its fallback when that gave most advice
        "coach": _driving_coach(adaptor) if adaptor else "none",
        "coach_configured": adaptor.coach.name if adaptor else "none",
        "hold_steps": hold_steps,
        "hold_start_speed_m_per_s": hold_start_speed,
        "hold_end_speed_m_per_s": hold_end_speed,
        "policy_metadata": getattr(policy, "metadata", None),
        "policy_served": _served_policy_name(policy),
        **chunk_stats,
    }
    record["task_metrics"] = env.task_metrics()
    if adaptor is not None:
        record["coach_stats"] = adaptor.runner.stats.as_dict()
        # one entry per advice the coach runner delivered (coach.runner.AdviceLogEntry); replayable
        record["advice_log"] = [e.as_dict() for e in adaptor.runner.advice_log]
        record["gain_clamp_events"] = adaptor.clamp_events
        record["controller_nonfinite_events"] = adaptor.controller.nonfinite_events  # ticks with a fault
        record["controller_faults"] = {k: n for k, n in adaptor.controller.fault_counts.items() if n}
        record["stiffness_by_phase"] = stiffness_by_phase(trace)
    return record, trace, frames


def episode_config(ep: EpisodeStepper, env: Env) -> dict[str, Any]:
    """The effective configuration of one episode, as plain JSON data: the protocol config (its
    force rule), the task's rates and impedance range, the baseline's fixed gains, the adaptor's
    config after the task filled in its per-task values, and what ``joint_torque_nm`` holds."""
    from compliantvla import tasks  # the registry imports the backends lazily

    task, cfg = ep.task, ep.config
    entry = tasks.TASKS.get(task.task_id)
    backend = entry.backend if entry is not None else "unknown"
    gains = env.baseline_gains
    adaptor = ep.adaptor
    protocol = dataclasses.asdict(cfg)
    protocol.pop("adaptor")  # the effective one is below (results' meta.config holds the knobs)
    return _plain(
        {
            "task": task.task_id,
            "backend": backend,
            "stage": ep.stage.value,
            "control_hz": task.control_hz,
            "physics_hz": task.physics_hz,
            "ticks_per_step": task.ticks_per_step,
            "impedance_range_n_per_m": [task.impedance_range.min_n_per_m, task.impedance_range.max_n_per_m],
            "protocol": protocol,
            "baseline_gains": None
            if gains is None
            else {
                "stiffness_n_per_m": gains.stiffness_n_per_m,
                "damping_ns_per_m": gains.damping_ns_per_m,
            },
            "adaptor": dataclasses.asdict(adaptor.config) if adaptor is not None else None,
            "joint_torque_source": torque_source(backend, ep.stage.value),
        }
    )


def _plain(value: Any) -> Any:
    """JSON-safe: tuples to lists, enums to values, numpy to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    return value


SERVED_NAME_KEYS = ("policy_name", "name", "model", "checkpoint")  # metadata keys naming the model


def _served_policy_name(policy: Policy) -> str | None:
    """The name a policy server gave its own policy in its metadata frame (openpi's server sends the
    checkpoint's ``policy_metadata``; ``compliantvla serve`` sends ``policy_name``); None if none."""
    meta = getattr(policy, "metadata", None)
    if isinstance(meta, dict):
        for key in SERVED_NAME_KEYS:
            value = meta.get(key)
            if isinstance(value, str) and value:
                return value
    return None


def _driving_coach(adaptor: Adaptor) -> str:
    runner = adaptor.runner
    if runner.stats.driver() == "coach" or runner.fallback is None:
        return adaptor.coach.name
    return f"fallback:{getattr(runner.fallback, 'name', type(runner.fallback).__name__)}"


def stiffness_by_phase(trace: dict) -> dict[str, dict]:
    """Mean/min/max applied stiffness per phase over an episode's env-rate samples."""
    out: dict[str, dict] = {}
    phases = trace["phase"]
    k = trace["stiffness_n_per_m"]
    for ph in sorted({p for p in phases if p}):
        sel = k[phases == ph]
        out[ph] = {
            "mean": sel.mean(0).tolist(),
            "min": sel.min(0).tolist(),
            "max": sel.max(0).tolist(),
            "samples": int(sel.shape[0]),
        }
    return out
