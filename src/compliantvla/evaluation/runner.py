"""Runs the two-stage protocol over tasks x seeds x stages, locally in a process pool.

Each job is one (task, stage, seeds) block run in one process with one env instance, so the
simulator is built once per block. Results come back as plain dicts; traces of every episode are
written to ``out/traces/<task>_<stage>_<seed>.npz``.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from compliantvla import tasks
from compliantvla.coach.factory import CoachSpec, build_coach
from compliantvla.envs.base import Env
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.formats import STAGES, Stage
from compliantvla.policies.factory import PolicySpec, make_policy
from compliantvla.tasks import task_ids


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation: which tasks, seeds, stages, policy, coach and protocol settings."""

    tasks: tuple[str, ...] = ("R1", "R2")
    episodes: int = 10
    seed: int = 0
    stages: tuple[str, ...] = STAGES
    severity: float = 1.0
    coach: str | CoachSpec = "offline"  # a kind name or a CoachSpec (plain values: pickles to workers)
    workers: int = 1
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    policy: PolicySpec = field(default_factory=PolicySpec)  # --policy ...: built in the worker

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))


# Each backend's task ids, from the one registry (compliantvla/tasks.py); kept for code that read them here.
MANISKILL_TASK_IDS = task_ids("maniskill")
LIBERO_TASK_IDS = task_ids("libero")


def make_env(task_id: str, render: bool = False) -> Env:
    """The env for a task id (``tasks.make_env``: the backend is imported only when used)."""
    return tasks.make_env(task_id, render=render)


def make_coach(spec: str | CoachSpec, task: str | None = None, seed: int | None = None):
    """The coach for one episode, built where it runs (in the worker) from plain config.

    ``spec`` is a kind (``offline``, ``rules``, ``scenario``, ``openai``, ``replay``) or a
    ``CoachSpec`` with the ``--coach-*`` flags; ``task``/``seed`` pick a replay's recorded episode.
    """
    return build_coach(spec, task, seed)


def _coach_needs_images(spec: str | CoachSpec) -> bool:
    return (CoachSpec(kind=spec) if isinstance(spec, str) else spec).needs_images


def validate_tasks(task_list: tuple[str, ...]) -> None:
    """Raise ValueError (``tasks.UnknownTaskError``) naming unknown ids and listing the known ones."""
    tasks.validate_task_ids(task_list)


def _run_block(
    task: str,
    stage: str,
    seeds: list[int],
    cfg: EvalConfig,
    trace_dir: str | None,
    on_episode: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Episodes of one (task, stage) on one env instance (built once: LIBERO takes ~5 s)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    coach_images = stage == Stage.ADAPTOR and _coach_needs_images(cfg.coach)
    needs_render = cfg.protocol.frame_every_steps > 0 or coach_images or cfg.policy.needs_images
    env = make_env(task, render=needs_render)
    out = []
    try:
        for seed in seeds:
            policy = make_policy(cfg.policy, task, cfg.severity, env)
            coach = make_coach(cfg.coach, task, seed) if stage == Stage.ADAPTOR else None
            record, trace, _ = run_episode(env, policy, stage, seed, coach, cfg.protocol)
            if hasattr(policy, "close"):
                policy.close()  # network clients: one connection per episode
            record["severity"] = cfg.severity
            if trace_dir:
                np.savez_compressed(
                    Path(trace_dir) / f"{task}_{stage}_{seed}.npz",
                    **{k: np.asarray(v, dtype=str if k == "phase" else None) for k, v in trace.items()},
                )
            out.append(record)
            if on_episode:
                on_episode(record)
    finally:
        env.close()
    return out


PARENT_WATCH_PERIOD_S = 0.2  # how often a pool worker checks that the evaluation is still alive


def _exit_with_parent(parent_pid: int) -> None:
    """Pool-worker initializer: exit as soon as the evaluation process is gone.

    A ``kill -9`` of ``eval`` gives its workers no signal: they would run their queued episodes and
    then idle forever. A daemon thread sees the worker re-parented (``getppid`` changes) within
    ``PARENT_WATCH_PERIOD_S`` and ends the process at once (no cleanup is owed: the results were the
    parent's to write).
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_WATCH_PERIOD_S)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def load_trace(path: str | os.PathLike) -> dict:
    """A trace ``.npz`` (``plots.load_trace``: a truncated file is a one-line ``ValueError``)."""
    from compliantvla.evaluation.plots import load_trace as read_trace

    return read_trace(path)


def run_eval(
    cfg: EvalConfig,
    out_dir: str | os.PathLike | None = None,
    on_episode: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Run every (task, stage, seed) episode; returns the records in task, seed, stage order."""
    validate_tasks(cfg.tasks)
    trace_dir = None
    if out_dir is not None:
        trace_dir = str(Path(out_dir) / "traces")
        Path(trace_dir).mkdir(parents=True, exist_ok=True)
    seeds = cfg.seeds
    n_chunks = max(1, min(cfg.workers, len(seeds)))
    blocks = [(t, s, seeds[i::n_chunks]) for t in cfg.tasks for s in cfg.stages for i in range(n_chunks)]
    records: list[dict] = []
    if cfg.workers <= 1:
        for task, stage, block in blocks:
            records.extend(_run_block(task, stage, block, cfg, trace_dir, on_episode))
    else:
        # One seed per job keeps the progress bar live; envs are rebuilt per job (~0.3 s).
        with ProcessPoolExecutor(
            max_workers=cfg.workers, initializer=_exit_with_parent, initargs=(os.getpid(),)
        ) as pool:
            futs = [pool.submit(_run_block, t, s, [seed], cfg, trace_dir) for t, s, b in blocks for seed in b]
            for fut in as_completed(futs):
                recs = fut.result()
                records.extend(recs)
                if on_episode:
                    on_episode(recs[0])
    order = {t: i for i, t in enumerate(cfg.tasks)}
    records.sort(key=lambda r: (order[r["task"]], r["seed"], STAGES.index(r["stage"])))
    return records
