"""``compliantvla record``: demonstrations in the LeRobot format, and the datasets of ``--record lerobot``.

``record --task R1 --episodes 50 --out DIR`` plays the task's stand-in policy (``policies/scripted``,
clean by default: ``--severity 0``) under the adaptor for seeds ``--seed .. --seed+N-1`` (or the
baseline's stiff controller, ``--stage baseline``) and writes ``DIR/lerobot``, a LeRobot dataset
(``evaluation/lerobot_dataset.py`` lists its features: both cameras, state, EE-delta actions,
wrench, K, D, alpha, phase, the coach's reasons), with the episodes' traces and records beside it
(``DIR/traces``, ``DIR/record.json``). ``--successes-only`` keeps the successful episodes only (the
dataset then has fewer than N). The episodes are exactly ``eval``'s (the same env step, force rule
and seeds), run in ``--workers`` processes.

The same module builds the dataset ``eval --record lerobot`` and ``run --record lerobot`` write
(``write_eval_datasets``, ``write_run_dataset``). Without lerobot installed, every path says in
one line which extra to install (``LeRobotUnavailableError``, an ``ImportError``: exit 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from compliantvla.coach.factory import COACH_KINDS
from compliantvla.formats import STAGES, Stage
from compliantvla.tasks import TASK_IDS

if TYPE_CHECKING:
    from compliantvla.envs.base import Env
    from compliantvla.evaluation.lerobot_dataset import DatasetSummary, LeRobotFrames

__all__ = [
    "add_record_parser",
    "check_max_steps",
    "cmd_record",
    "describe",
    "known_task",
    "out_folder",
    "write_eval_datasets",
    "write_run_dataset",
]

RECORD_JSON = "record.json"


def known_task(args: argparse.Namespace) -> str:
    """``--task``, stripped; a ValueError unless it names a task."""
    from compliantvla.tasks import TASKS

    task = args.task.strip()
    if task not in TASKS:
        raise ValueError(f"--task {args.task!r}: unknown; expected one of {', '.join(TASK_IDS)}")
    return task


def check_max_steps(args: argparse.Namespace) -> None:
    """``--max-steps``: none (the task's) or >= 2."""
    if args.max_steps is not None and args.max_steps < 2:
        raise ValueError(
            f"--max-steps must be >= 2 (a frame pairs a step with the next), got {args.max_steps}"
        )


def out_folder(text: str) -> Path:
    """``--out``, created (a file there: ``NotADirectoryError``, one line at the CLI)."""
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(20, "Not a directory", str(out))
    out.mkdir(parents=True, exist_ok=True)
    return out


def describe(summary: DatasetSummary) -> str:
    """One line: where the dataset is and what it holds."""

    def count(n: int, what: str) -> str:
        return f"{n} {what}{'' if n == 1 else 's'}"

    skipped = f", {count(len(summary.skipped), 'episode')} left out" if summary.skipped else ""
    return (
        f"{summary.root} ({count(summary.episodes, 'episode')}, {count(summary.frames, 'frame')}, "
        f"{summary.size_bytes / 1e6:.1f} MB{skipped})"
    )


def write_eval_datasets(
    out: Path, records: list[dict], severities: tuple[float, ...]
) -> list[DatasetSummary]:
    """The LeRobot dataset of an ``eval --record lerobot`` run: ``out/lerobot`` (a severity sweep:
    ``out/severity_<s>/lerobot`` per severity), from the bundles of ``records`` in their order
    (``journal.sort_records``: task, seed, stage), resumed episodes included."""
    from compliantvla.evaluation.lerobot_dataset import DATASET_DIR, bundle_path, write_dataset

    summaries = []
    for sev in severities:
        sub = out if len(severities) == 1 else out / f"severity_{sev:g}"
        names = [
            f"{r['task']}_{r['stage']}_{r['seed']}"
            for r in records
            if len(severities) == 1 or float(r.get("severity", sev)) == float(sev)
        ]
        bundles = [bundle_path(sub, n) for n in names]
        bundles = [p for p in bundles if p.exists()]  # none for an episode that ended in a crash
        if bundles:
            summaries.append(write_dataset(sub / DATASET_DIR, bundles))
    return summaries


def write_run_dataset(
    out: Path, frames: LeRobotFrames, trace: dict, record: dict, env: Env
) -> DatasetSummary:
    """``run --record lerobot``: the one episode as ``out/lerobot`` (its bundle in
    ``out/lerobot_episodes/episode.npz``)."""
    from compliantvla.evaluation.lerobot_dataset import DATASET_DIR, bundle_path, write_dataset

    path = bundle_path(out, "episode")
    frames.save(path, trace, record, env)
    return write_dataset(out / DATASET_DIR, [path])


def add_record_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """The ``record`` subcommand."""
    from compliantvla.tasks import TASKS

    stand_ins = [t for t in TASK_IDS if TASKS[t].stand_in is not None]
    p = sub.add_parser(
        "record",
        help="demonstrations from the stand-in policies as a LeRobot dataset (images, state, actions, "
        "wrench, K, D, phase)",
        parents=[common],
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("--task", required=True, help=f"one task id: {', '.join(stand_ins)}")
    p.add_argument("--episodes", type=int, default=50, help="episodes (seeds) to play (default: 50)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default: 0)")
    p.add_argument("--out", required=True, help="output folder: lerobot/ (the dataset), traces/, record.json")
    p.add_argument(
        "--stage",
        default=Stage.ADAPTOR.value,
        choices=list(STAGES),
        help="adaptor (coach + VIC, default) or baseline (the stiff controller)",
    )
    p.add_argument(
        "--severity",
        type=float,
        default=0.0,
        help="the stand-in's imperfection severity (default: 0, clean demonstrations)",
    )
    p.add_argument("--coach", default="offline", choices=list(COACH_KINDS), help="the adaptor's coach")
    p.add_argument(
        "--successes-only", action="store_true", help="keep only the successful episodes in the dataset"
    )
    p.add_argument(
        "--max-steps", type=int, default=None, help="env steps per episode at most (default: the task's)"
    )
    p.add_argument(
        "--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default: 2)"
    )
    from compliantvla.cli_teleop import add_teleop_args
    from compliantvla.robots.cli_franka import add_robot_run_args

    add_teleop_args(p)  # --teleop keyboard|spacemouse: a human drives (cli_teleop.py)
    add_robot_run_args(p)  # --robot franka: teleop on the robot (or a robot-sim)
    p.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    """Play the episodes, then build ``--out/lerobot``; 1 when every episode ended in error."""
    from compliantvla.evaluation import report
    from compliantvla.evaluation.lerobot_dataset import (
        DATASET_DIR,
        bundle_path,
        import_lerobot,
        write_dataset,
    )
    from compliantvla.evaluation.protocol import ProtocolConfig
    from compliantvla.evaluation.runner import EvalConfig, run_eval
    from compliantvla.tasks import TASKS

    if getattr(args, "teleop", "none") != "none":  # a human drives (cli_teleop.py)
        from compliantvla.cli_teleop import cmd_record_teleop

        return cmd_record_teleop(args)
    if getattr(args, "robot", "sim") == "franka":
        raise ValueError("--robot franka records from a human: add --teleop keyboard or --teleop spacemouse")
    task = known_task(args)
    if TASKS[task].stand_in is None:
        raise ValueError(f"--task {task}: has no stand-in policy to record")
    if args.episodes < 1 or args.workers < 1:
        raise ValueError(f"--episodes and --workers must be >= 1, got {args.episodes} and {args.workers}")
    if not args.severity >= 0:
        raise ValueError(f"--severity must be >= 0, got {args.severity:g}")
    check_max_steps(args)
    import_lerobot()  # before any episode runs: one line naming the extra when it is missing
    out = out_folder(args.out)
    cfg = EvalConfig(
        tasks=(task,),
        episodes=args.episodes,
        seed=args.seed,
        stages=(args.stage,),
        severity=args.severity,
        coach=args.coach,
        workers=args.workers,
        protocol=ProtocolConfig(max_env_steps=args.max_steps),
        record=("lerobot",),
    )
    t0 = time.perf_counter()
    records = run_eval(cfg, out)
    play_s = time.perf_counter() - t0
    bundles = [bundle_path(out, f"{r['task']}_{r['stage']}_{r['seed']}") for r in records]
    summary = None
    keep = ("success",) if args.successes_only else None
    kept = [r for r in records if r["steps"] >= 2 and (keep is None or r["outcome"] in keep)]
    if kept:
        summary = write_dataset(out / DATASET_DIR, [p for p in bundles if p.exists()], keep_outcomes=keep)
    wall_s = time.perf_counter() - t0
    meta: dict[str, Any] = {
        "command": "compliantvla record",
        "task": task,
        "stage": args.stage,
        "severity": args.severity,
        "coach": args.coach if args.stage == Stage.ADAPTOR else "none",
        "seeds": cfg.seeds,
        "successes_only": args.successes_only,
        "play_s": play_s,
        "wall_s": wall_s,
        "dataset": None if summary is None else str(summary.root),
    }
    (out / RECORD_JSON).write_text(
        json.dumps(report.to_jsonable({"meta": meta, "episodes": records}), indent=2)
    )
    outcomes = Counter(r["outcome"] for r in records)
    told = ", ".join(f"{n} {k}" for k, n in sorted(outcomes.items()))
    print(f"{task} {args.stage}: {len(records)} episodes ({told}) in {play_s:.0f} s")
    if summary is None:
        why = "no successful episode" if args.successes_only else "no episode reached 2 env steps"
        print(f"compliantvla record: {why}: no dataset written", file=sys.stderr)
        return 1
    print(f"lerobot: {describe(summary)}, {wall_s:.0f} s in all")
    return 1 if outcomes.get("error", 0) == len(records) else 0
