"""``compliantvla record --teleop keyboard|spacemouse``: demonstrations a human drives, as LeRobot data.

The operator steers the task's arm through a teleop source (``policies/teleop.py``: the keyboard
of the controlling terminal, or a SpaceMouse) in real time (env steps paced to the wall clock,
``ProtocolConfig.realtime``), episode after episode, seeds ``--seed``, ``--seed+1``, ... until
``--episodes`` episodes are kept. Each episode waits for Enter at its start, then runs the same env
step as ``eval`` (``evaluation.protocol.run_episode``; on ``--robot franka``
``robots.franka.run_robot_episode``), with a one-line status on the terminal at every env step (step,
TCP position, |F| per axis, K, the coach's phase, gripper, speed). It ends by the env's verdict
(success, force violation, task failure), the step limit, or the operator: Enter ends it and keeps
it (on a real robot, where nothing judges the task, Enter is the operator's "success"; elsewhere
an episode ended before success is a ``task_failure`` "ended by the operator"), x discards it (the
same seed is not replayed: the next one comes), q discards it and stops. Ctrl-C stops too. The kept
episodes become ``--out/lerobot`` (``evaluation/lerobot_dataset.py``), with their traces
(``--out/traces``) and ``--out/record.json`` (every episode, discarded ones included, with the
teleop statistics in ``policy_metadata``).

On the robot (``--robot franka --robot-ip IP``, R1/R2; 127.0.0.1: a ``compliantvla robot-sim``) the
dataset's images come from ``--wrist-camera``/``--overview-camera`` (none: a dataset without
images); its state, wrench, K and D are the robot path's (``run_robot_episode``'s trace), the
joints and TCP orientation read after each env step.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compliantvla.formats import Stage
from compliantvla.policies.teleop import (
    TELEOP_KINDS,
    EpisodeEnd,
    TeleopConfig,
    TeleopPolicy,
    make_teleop,
    task_config,
)
from compliantvla.rotations import mat_to_rotvec

if TYPE_CHECKING:
    import argparse

    from compliantvla.evaluation.protocol import FrameInfo

__all__ = ["OperatorEndedEnv", "StatusLine", "add_teleop_args", "cmd_record_teleop", "status_text"]

# the env's failure reason when the operator ended the episode (OperatorEndedEnv.failure)
OPERATOR_ENDS = {
    EpisodeEnd.KEEP: "ended by the operator (Enter) before the task succeeded",
    EpisodeEnd.DISCARD: "discarded by the operator (x)",
    EpisodeEnd.QUIT: "discarded by the operator (q: recording stopped)",
}


def add_teleop_args(p: argparse.ArgumentParser) -> None:
    """``record``'s teleop flags (the robot flags come from ``robots.cli_franka.add_robot_run_args``)."""
    defaults = TeleopConfig()
    p.add_argument(
        "--teleop",
        default="none",
        choices=["none", *TELEOP_KINDS],
        help="none: the stand-in policy plays; keyboard (the terminal's keys) or spacemouse: a human "
        "drives, in real time (docs/DATASETS.md lists the keys)",
    )
    p.add_argument(
        "--teleop-step-m",
        type=float,
        default=defaults.step_m,
        help="teleop translation per env step while a key is held (SpaceMouse: at full deflection) [m]",
    )
    p.add_argument(
        "--teleop-step-rad",
        type=float,
        default=defaults.step_rad,
        help="teleop rotation per env step likewise [rad]",
    )


def status_text(
    step: int,
    ee_pos_m: np.ndarray,
    wrench_n: np.ndarray,
    stiffness_n_per_m: np.ndarray,
    phase: str,
    teleop: TeleopPolicy,
) -> str:
    """The one-line status of an env step: step, TCP position [m], force per axis [N], K [N/m],
    phase, gripper command and the teleop's speed factor."""
    p, f, k = ee_pos_m, wrench_n, stiffness_n_per_m
    grip = "closed" if teleop.gripper > 0 else "open"
    return (
        f"step {step:4d}  ee {p[0]:.3f} {p[1]:.3f} {p[2]:.3f} m  F {f[0]:+5.1f} {f[1]:+5.1f} {f[2]:+5.1f} N  "
        f"K {k[0]:.0f} {k[1]:.0f} {k[2]:.0f}  {phase or '-'}  grip {grip}  speed x{teleop.speed:.2f}"
    )


def show_status(teleop: TeleopPolicy, *fields: Any) -> None:
    """``status_text(*fields, teleop)`` on the teleop's terminal, one line rewritten in place
    (carriage return, erase to the end of the line)."""
    teleop.say(f"\r{status_text(*fields, teleop)}\x1b[K")


class StatusLine:
    """A ``protocol.FrameSink`` that prints the step's status on the teleop's terminal (``show_status``)."""

    def __init__(self, teleop: TeleopPolicy) -> None:
        self.teleop = teleop
        self.step = 0

    def add_frame(self, images: dict[str, np.ndarray], info: FrameInfo) -> None:
        """Print the status of the step that produced ``info``."""
        show_status(
            self.teleop, self.step, info.row["ee_pos_m"], info.wrench_n, info.stiffness_n_per_m, info.phase
        )
        self.step += 1


class OperatorEndedEnv:
    """The env, with the operator's end of the episode as its verdict: after the operator ended the
    episode (``teleop.end``), ``failure()`` says so (unless the task succeeded), so the episode ends
    at that env step through the protocol's own rules. ``operator_judges`` (a real robot: nothing
    judges the task): Enter counts as success. Everything else is the env's (attribute access is
    passed on).

    ``on_step`` (the robot path) is called once per env step, from ``success()``, which both episode
    loops call after every env step that did not end by force.
    """

    def __init__(
        self,
        env: Any,
        teleop: TeleopPolicy,
        operator_judges: bool = False,
        on_step: Callable[[], None] | None = None,
    ) -> None:
        self._env = env
        self._teleop = teleop
        self._operator_judges = operator_judges
        self._on_step = on_step

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def success(self) -> bool:
        """The env's judge; with ``operator_judges``, the operator's Enter."""
        if self._on_step is not None:
            self._on_step()
        if self._env.success():
            return True
        return self._operator_judges and self._teleop.end is EpisodeEnd.KEEP

    def failure(self) -> str | None:
        """The env's failure, or the operator's end of the episode."""
        fail = self._env.failure()
        if fail:
            return fail
        end = self._teleop.end
        return None if end is None else OPERATOR_ENDS[end]


class _RobotSteps:
    """The robot path's per-step columns its trace lacks for the dataset (action, joints, TCP
    orientation) and each step's camera images, taken after every env step (``OperatorEndedEnv.on_step``)."""

    def __init__(self, env: Any, teleop: TeleopPolicy) -> None:
        self.env, self.teleop = env, teleop
        self.action: list[np.ndarray] = []
        self.joint_pos_rad: list[np.ndarray] = []
        self.ee_rotvec_rad: list[np.ndarray] = []
        self.images: dict[str, list[np.ndarray]] = {"wrist": [], "overview": []}
        self.last_row = np.zeros(7)

    def __call__(self) -> None:
        s = self.env.robot_state()
        self.action.append(self.last_row.copy())
        self.joint_pos_rad.append(np.array(s.q_rad[:7], dtype=np.float64))
        self.ee_rotvec_rad.append(mat_to_rotvec(s.tcp_rot_base))
        for cam, img in self.env.render().items():
            if cam in self.images:
                self.images[cam].append(np.asarray(img, dtype=np.uint8))
        law = getattr(getattr(self.env, "loop", None), "law", None)
        k = np.asarray(getattr(law, "stiffness", np.zeros(3)), dtype=np.float64)
        phase = getattr(getattr(law, "adaptor", None), "phase", None)
        show_status(
            self.teleop,
            len(self.action) - 1,
            s.tcp_pos_base_m,
            s.wrench_base_n,
            k,
            phase.value if phase else "",
        )

    def trace(
        self, trace: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], dict[str, list[np.ndarray]]]:
        """The robot trace with the columns ``episode_frames`` needs, cut to the steps both hold."""
        n = min(len(trace["time_s"]), len(self.action))
        out = {k: np.asarray(v)[:n] for k, v in trace.items()}
        out["action"] = np.asarray(self.action[:n]).reshape(n, 7)
        out["joint_pos_rad"] = np.asarray(self.joint_pos_rad[:n]).reshape(n, 7)
        out["ee_rotvec_rad"] = np.asarray(self.ee_rotvec_rad[:n]).reshape(n, 3)
        images = {cam: imgs[:n] for cam, imgs in self.images.items() if len(imgs) >= n and n}
        return out, images


class _RowTap:
    """The teleop, remembering the row it answered last (the robot path's trace has no action column)."""

    def __init__(self, teleop: TeleopPolicy, steps: _RobotSteps) -> None:
        self._teleop, self._steps = teleop, steps

    def __getattr__(self, name: str) -> Any:
        return getattr(self._teleop, name)

    def reset(self, seed: int) -> None:
        self._teleop.reset(seed)

    def infer(self, obs: Any) -> Any:
        chunk = self._teleop.infer(obs)
        self._steps.last_row = np.asarray(chunk.actions[0], dtype=np.float64)
        return chunk


def _check(args: argparse.Namespace) -> str:
    from compliantvla.cli_record import check_max_steps, known_task

    task = known_task(args)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    check_max_steps(args)
    if args.robot == "franka":
        from compliantvla.robots.cli_franka import ROBOT_TASKS

        if not args.robot_ip:
            raise ValueError("--robot franka needs --robot-ip (127.0.0.1 for a `compliantvla robot-sim`)")
        if task not in ROBOT_TASKS:
            raise ValueError(f"--robot franka records one of {', '.join(ROBOT_TASKS)}, got {task!r}")
    return task


def cmd_record_teleop(args: argparse.Namespace) -> int:
    """Record teleoperated episodes (the module docstring); 130 after Ctrl-C (the episodes kept so far
    are written), 1 when no episode was kept."""
    from compliantvla.cli_record import RECORD_JSON, describe, out_folder
    from compliantvla.evaluation import report
    from compliantvla.evaluation.lerobot_dataset import (
        DATASET_DIR,
        LeRobotFrames,
        bundle_path,
        episode_frames,
        import_lerobot,
        save_bundle,
        write_dataset,
    )
    from compliantvla.evaluation.protocol import EpisodeRecording, ProtocolConfig, run_episode
    from compliantvla.evaluation.runner import _save_trace, make_coach, make_env
    from compliantvla.tasks import TASKS

    task = _check(args)
    teleop_cfg = task_config(task, step_m=args.teleop_step_m, step_rad=args.teleop_step_rad)
    import_lerobot()  # before the operator starts: one line naming the extra when it is missing
    out = out_folder(args.out)
    (out / "traces").mkdir(exist_ok=True)
    protocol = ProtocolConfig(realtime=True, replan_steps=1, max_env_steps=args.max_steps)
    robot = args.robot == "franka"
    env: Any = None
    if robot:
        from compliantvla.robots.cameras import parse_camera_spec
        from compliantvla.robots.cli_franka import load_safety
        from compliantvla.robots.franka import FrankaEnv, FrankaEnvConfig, FrankaError, is_loopback

        for name, spec in {"wrist": args.wrist_camera, "overview": args.overview_camera}.items():
            cam = parse_camera_spec(name, spec, args.robot_ip)
            if cam is not None:
                cam.check_available()
        env_cfg = FrankaEnvConfig(
            robot_ip=args.robot_ip,
            task_id=task,
            safety=load_safety(args.robot_safety),
            confirm_user_stop=args.confirm_user_stop,
            wrist_camera=args.wrist_camera,
            overview_camera=args.overview_camera,
            camera_fit=args.camera_fit,
        )
    teleop = make_teleop(args.teleop, teleop_cfg)  # takes the terminal (or the device) now
    teleop.raise_on_end = False  # OperatorEndedEnv ends the episode at the env step after the key
    records: list[dict] = []
    kept: list[Path] = []
    interrupted = False
    stopped = ""
    t0 = time.perf_counter()
    seed = args.seed
    try:
        if robot:
            try:
                env = FrankaEnv(env_cfg, log=lambda line: teleop.say(f"{line}\n"))
            except FrankaError as err:
                raise ConnectionError(f"robot stopped: {err}") from err
            operator_judges = env.channel is None and not is_loopback(args.robot_ip)
        else:
            env = make_env(task, render=True)  # both cameras every env step: the dataset's images
            operator_judges = False
        while len(kept) < args.episodes:
            teleop.say(f"\n{task} {args.stage}: episode {len(kept) + 1} of {args.episodes}")
            coach = make_coach(args.coach, task, seed) if args.stage == Stage.ADAPTOR else None
            name = f"{task}_{args.stage}_{seed}"
            if robot:
                from compliantvla.robots.franka import run_robot_episode

                steps = _RobotSteps(env, teleop)
                wrapped = OperatorEndedEnv(env, teleop, operator_judges, on_step=steps)
                try:
                    record, trace, _samples = run_robot_episode(
                        wrapped, _RowTap(teleop, steps), args.stage, seed, coach, protocol
                    )
                except FrankaError as err:
                    raise ConnectionError(f"robot stopped: {err}") from err
                trace, images = steps.trace(trace)
                record.setdefault("policy_metadata", teleop.metadata)  # run_episode's record has it
            else:
                frames = LeRobotFrames(StatusLine(teleop), 1)
                recording = EpisodeRecording(video=frames, video_every_steps=1)
                wrapped = OperatorEndedEnv(env, teleop)
                record, trace, _ = run_episode(wrapped, teleop, args.stage, seed, coach, protocol, recording)
                images = frames.images
            record["kept"] = False
            records.append(record)
            end = teleop.end
            if end in (None, EpisodeEnd.KEEP) and record["outcome"] != "error" and record["steps"] >= 2:
                _save_trace(out / "traces" / f"{name}.npz", trace)
                path = bundle_path(out, name)
                save_bundle(
                    path,
                    episode_frames(trace, record, images),
                    record,
                    instruction=env.task.instruction,
                    fps=env.task.control_hz,
                    backend="franka" if robot else TASKS[task].backend,  # _check: a known task
                )
                record["kept"] = True
                kept.append(path)
            rate = record.get("env_step_rate_hz")
            teleop.say(
                f"\r\x1b[Kseed {seed}: {record['outcome']} {record['reason']} ({record['steps']} steps, "
                f"{rate or 0:.1f} Hz) -> {'kept' if record['kept'] else 'discarded'}\n"
            )
            seed += 1
            if end is EpisodeEnd.QUIT:
                break
            if robot and record["outcome"] == "error" and record["reason"].startswith("robot:"):
                stopped = record["reason"]
                if args.auto_recover:
                    env.recover()
                    teleop.say("robot: automatic_error_recovery done; the arm holds its pose\n")
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        teleop.close()
        if env is not None:
            env.close()
    play_s = time.perf_counter() - t0
    keep_outcomes = ("success",) if args.successes_only else None
    summary = None
    if any(r["kept"] and (keep_outcomes is None or r["outcome"] == "success") for r in records):
        summary = write_dataset(out / DATASET_DIR, kept, keep_outcomes=keep_outcomes)
    elif (out / DATASET_DIR).exists():
        shutil.rmtree(out / DATASET_DIR)  # an old dataset would pass for this session's
    meta: dict[str, Any] = {
        "command": "compliantvla record --teleop",
        "teleop": args.teleop,
        "task": task,
        "stage": args.stage,
        "robot": args.robot,
        "robot_ip": args.robot_ip if robot else None,
        "coach": args.coach if args.stage == Stage.ADAPTOR else "none",
        "teleop_step_m": args.teleop_step_m,
        "teleop_step_rad": args.teleop_step_rad,
        "realtime": True,
        "interrupted": interrupted,
        "successes_only": args.successes_only,
        "play_s": play_s,
        "dataset": None if summary is None else str(summary.root),
    }
    (out / RECORD_JSON).write_text(
        json.dumps(report.to_jsonable({"meta": meta, "episodes": records}), indent=2)
    )
    outcomes = Counter(r["outcome"] for r in records if r["kept"])
    told = ", ".join(f"{n} {k}" for k, n in sorted(outcomes.items())) or "none"
    discarded = sum(not r["kept"] for r in records)
    print(
        f"{task} {args.stage} teleop {args.teleop}: {len(kept)} episodes kept ({told}), {discarded} "
        f"discarded, in {play_s:.0f} s"
    )
    if summary is not None:
        print(f"lerobot: {describe(summary)}")
    if stopped:
        print(f"compliantvla record: {stopped}", file=sys.stderr)
        return 1
    if interrupted:
        print("compliantvla record: interrupted; the episodes kept so far are written", file=sys.stderr)
        return 130
    if summary is None:
        why = "no successful episode" if args.successes_only and kept else "no episode kept"
        print(f"compliantvla record: {why}: no dataset written", file=sys.stderr)
        return 1
    return 0
