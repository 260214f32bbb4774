"""The robot commands of the CLI: ``run --robot franka`` and ``robot-sim`` (``cli.py`` dispatches).

Kept apart from ``cli.py`` so the simulator's process never imports pylibfranka and the client's
never imports franky_sim (the two cannot share a process).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROBOT_TASKS = ("R1", "R2")


def add_robot_run_args(p: argparse.ArgumentParser) -> None:
    """``run``'s robot flags."""
    p.add_argument(
        "--robot",
        default="sim",
        choices=["sim", "franka"],
        help="sim: the task's simulator; franka: a Franka (or `robot-sim`) at --robot-ip through pylibfranka",
    )
    p.add_argument(
        "--robot-ip", default=None, help="the Franka's address (127.0.0.1: a `robot-sim` on loopback)"
    )
    p.add_argument(
        "--confirm-user-stop",
        action="store_true",
        help="confirm the robot's user stop is in reach (required for an address that is not loopback)",
    )
    p.add_argument(
        "--robot-safety",
        default=None,
        metavar="FILE.json",
        help="the Franka's safety limits (fields of robots.franka.FrankaSafetyConfig; the rest keep "
        "their defaults, all printed before motion)",
    )
    p.add_argument(
        "--auto-recover",
        action="store_true",
        help="after a robot stop, run libfranka's automatic_error_recovery before exiting",
    )
    camera_help = (
        "none | sim (robot-sim renders it) | realsense[:SERIAL|:FILE.db3] | opencv:INDEX|PATH, optionally "
        "@HZ; its own thread, 224x224 RGB (docs/franka.md)"
    )
    p.add_argument("--wrist-camera", default="none", metavar="SPEC", help=f"the wrist camera: {camera_help}")
    p.add_argument(
        "--overview-camera", default="none", metavar="SPEC", help="the overview camera (same specs)"
    )
    p.add_argument(
        "--camera-fit",
        default="crop",
        choices=["crop", "pad"],
        help="to 224x224: crop the centred square (default) or pad the whole picture with black bars",
    )


def add_robot_sim_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """The ``robot-sim`` subcommand."""
    p = sub.add_parser(
        "robot-sim",
        help="a Franka protocol simulator with the task's scene on loopback (franky-sim's MuJoCo server)",
        parents=[common],
    )
    p.add_argument("--task", default="R2", help="the scene: R1 (push the box) or R2 (wipe the board)")
    p.add_argument("--hostname", default="127.0.0.1", help="loopback address to serve on (127.x.y.z)")
    p.add_argument(
        "--seed", type=int, default=0, help="the scene's first layout (each client reset names its own)"
    )
    p.add_argument(
        "--realtime",
        type=float,
        default=1.0,
        help="pace: 1.0 = 1 kHz wall clock (at most; a loaded machine runs slower), 0 = as fast as it can",
    )
    p.set_defaults(func=cmd_robot_sim)


def cmd_robot_sim(args: argparse.Namespace) -> int:
    from compliantvla.robots.franka import is_loopback
    from compliantvla.robots.robot_sim import serve

    if not is_loopback(args.hostname):
        raise ValueError(f"--hostname {args.hostname}: robot-sim serves on a loopback address (127.x.y.z)")
    if args.realtime < 0:
        raise ValueError(f"--realtime must be >= 0, got {args.realtime:g}")
    return serve(args.task, args.hostname, args.seed, args.realtime if args.realtime > 0 else False)


def load_safety(path: str | None) -> Any:
    """``FrankaSafetyConfig`` from a JSON file of its fields (None: the defaults); a bad file or
    field is a ValueError naming it (one line at the CLI)."""
    from dataclasses import fields

    from compliantvla.robots.franka import FrankaSafetyConfig

    if path is None:
        return FrankaSafetyConfig()
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--robot-safety {path}: not JSON ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"--robot-safety {path}: expected a JSON object of FrankaSafetyConfig fields")
    known = {f.name for f in fields(FrankaSafetyConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"--robot-safety {path}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return FrankaSafetyConfig(**values)


def cmd_run_franka(
    args: argparse.Namespace,
    configs: Callable[[argparse.Namespace], Any],
    out_dir: Callable[[str], Path],
    user_error: type[Exception],
) -> int:
    """``run --robot franka``: one episode through pylibfranka; writes episode.json, trace.npz and
    samples.npz (the 1 kHz samples, ``robots.franka.SAMPLE_FIELDS``).

    ``configs``, ``out_dir`` and ``user_error`` are ``cli.py``'s (``_configs``, ``_out_dir``,
    ``UserError``), passed in because under ``python -m compliantvla.cli`` that module is
    ``__main__`` and importing it again would give a second, unrelated ``UserError``.
    """
    UserError = user_error  # the class, under its usual name
    from compliantvla.evaluation import report
    from compliantvla.evaluation.runner import make_coach
    from compliantvla.formats import Stage
    from compliantvla.policies.factory import make_policy
    from compliantvla.robots.franka import (
        SAMPLE_FIELDS,
        FrankaEnv,
        FrankaEnvConfig,
        FrankaError,
        run_robot_episode,
    )

    if not args.robot_ip:
        raise UserError("--robot franka needs --robot-ip (127.0.0.1 for a `compliantvla robot-sim`)")
    tasks = tuple(t.strip() for t in args.task.split(",") if t.strip())
    if len(tasks) != 1 or tasks[0] not in ROBOT_TASKS:
        raise UserError(f"--robot franka runs one of {', '.join(ROBOT_TASKS)}, got {args.task!r}")
    if len(args.severity) != 1:
        raise UserError("run takes one --severity value (eval takes a list)")
    args.task = tasks[0]
    cfgs = configs(args)
    out = out_dir(args.out)
    from compliantvla.robots.cameras import parse_camera_spec

    specs = {"wrist": args.wrist_camera, "overview": args.overview_camera}
    # a malformed spec or a missing library: one line, before connecting
    cams = [parse_camera_spec(name, spec, args.robot_ip) for name, spec in specs.items()]
    for cam in cams:
        if cam is not None:
            cam.check_available()
    coach_images = args.stage == Stage.ADAPTOR and cfgs.coach.needs_images
    if (cfgs.policy.needs_images or coach_images) and None in cams:
        who = "--policy " + cfgs.policy.kind if cfgs.policy.needs_images else "--coach " + cfgs.coach.kind
        raise UserError(
            f"{who} needs camera images: pass --wrist-camera and --overview-camera (sim for a robot-sim; "
            "realsense, opencv:INDEX on a robot)"
        )
    coach = make_coach(cfgs.coach, args.task, args.seed) if args.stage == Stage.ADAPTOR else None
    policy = make_policy(cfgs.policy, args.task, args.severity[0], None)
    env_cfg = FrankaEnvConfig(
        robot_ip=args.robot_ip,
        task_id=args.task,
        safety=load_safety(args.robot_safety),
        confirm_user_stop=args.confirm_user_stop,
        wrist_camera=args.wrist_camera,
        overview_camera=args.overview_camera,
        camera_fit=args.camera_fit,
    )
    try:
        env = FrankaEnv(env_cfg)
    except FrankaError as err:
        raise UserError(f"robot stopped: {err}", 1) from err
    try:
        try:
            record, trace, samples = run_robot_episode(
                env, policy, args.stage, args.seed, coach, cfgs.protocol
            )
        except FrankaError as err:  # before the episode: the move to its start
            raise UserError(f"robot stopped: {err}", 1) from err
        stopped = record["outcome"] == "error" and record["reason"].startswith("robot:")
        if stopped and args.auto_recover:
            env.recover()
            print("robot: automatic_error_recovery done; the arm holds its pose")
    finally:
        env.close()
    record["severity"] = args.severity[0]
    np.savez_compressed(
        out / "samples.npz",
        samples=samples,
        fields=json.dumps({k: [v.start, v.stop] for k, v in SAMPLE_FIELDS.items()}),
    )
    np.savez_compressed(
        out / "trace.npz", **{k: np.asarray(v, dtype=str if k == "phase" else None) for k, v in trace.items()}
    )
    (out / "episode.json").write_text(json.dumps(report.to_jsonable({"episode": record}), indent=2))
    ts = record["tick_stats"]
    if "robot_period_ms" in ts:
        rp, wp = ts["robot_period_ms"], ts["wall_period_ms"]
        print(
            f"1 kHz loop: {ts['samples']} cycles; period robot time p50/p99/max "
            f"{rp['p50']:.2f}/{rp['p99']:.2f}/{rp['max']:.2f} ms, "
            f"wall {wp['p50']:.2f}/{wp['p99']:.2f}/{wp['max']:.2f} ms; missed cycles "
            f"{ts['missed_cycles']} (at most {ts['max_missed_in_a_row']} in a row); limiter acted on "
            f"{record['rate_limited_ticks']} ticks"
        )
    for name, cam in record.get("cameras", {}).items():
        age = cam.get("age_ms", {})
        p50, p99, top = (age.get(k, float("nan")) for k in ("p50", "p99", "max"))
        rate = f"{cam['rate_hz']:.1f} Hz" if cam.get("rate_hz") else "no rate"
        failed = f"; {cam['error']}" if cam.get("error") else ""
        print(
            f"{name} camera {cam['source']}: {cam['frames']} frames, {rate}; frame age at reads "
            f"p50/p99/max {p50:.0f}/{p99:.0f}/{top:.0f} ms, {cam['stale_reads']} of {cam['reads']} "
            f"reads stale{failed}"
        )
    print(
        f"{args.task} {args.stage} seed {args.seed} on franka {args.robot_ip}: {record['outcome']} "
        f"{record['reason']} steps {record['steps']}; peak |F| {max(record['peak_force_n']):.1f} N (env), "
        f"{max(record['peak_force_physics_n']):.1f} N (1 kHz) -> {out}"
    )
    if stopped:
        hint = (
            ""
            if args.auto_recover
            else "; once the cause is cleared, --auto-recover runs libfranka's automatic_error_recovery"
        )
        raise UserError(f"{record['reason']}{hint}", 1)
    if record["outcome"] == "error" and record["reason"].startswith("camera:"):
        raise UserError(record["reason"], 1)  # a camera stopped delivering: the arm held its pose
    return 1 if record["outcome"] == "error" else 0
