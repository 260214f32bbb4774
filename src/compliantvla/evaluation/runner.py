"""Runs the two-stage protocol over tasks x seeds x stages, locally or in a process pool.

Every episode is one job. Sequentially (``workers=1``) and in each pool worker, one env is built and
kept for all the episodes that process runs (``_EnvCache``: rebuilt only when the task changes;
LIBERO takes ~5 s per build); ``env.reset(seed)`` sets the whole initial state, so the records do not
depend on which process ran which episode (``tests/test_eval_workers.py``). Results come back as
plain dicts; traces of every episode are written (via a rename: never half-written) to
``out/traces/<task>_<stage>_<seed>.npz``; with ``tick_log`` the physics-rate log beside it
(``<task>_<stage>_<seed>.ticks.npz``), with ``record`` "video" ``out/videos/<task>_<stage>_<seed>.mp4``,
with "rerun" ``out/rerun/<task>_<stage>_<seed>.rrd`` (``viewer_url``: streamed live to a rerun viewer),
with "lerobot" the episode's dataset frames ``out/lerobot_episodes/<task>_<stage>_<seed>.npz`` (the
caller builds the LeRobot dataset from them: ``evaluation/lerobot_dataset.py``).
With ``ray_address`` the same jobs run on a Ray cluster instead (``evaluation/ray_pool.py``).
With a ``journal`` (``evaluation/journal.py``) each record is appended and fsync-ed the moment it
is back, and the episodes the journal already holds are skipped (``eval --resume``).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing.util import Finalize
from pathlib import Path

import numpy as np

from compliantvla import tasks
from compliantvla.coach.factory import CoachSpec, build_coach
from compliantvla.envs.base import Env
from compliantvla.evaluation.frame_sinks import fan_out
from compliantvla.evaluation.journal import EpisodeJournal, EpisodeKey
from compliantvla.evaluation.protocol import EpisodeRecording, ProtocolConfig, run_episode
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
    # what each episode keeps beyond its record and trace (never changes the episode): the
    # physics-rate tick log (--tick-log) and RECORD_KINDS (--record video,rerun)
    tick_log: bool = False
    record: tuple[str, ...] = ()
    video_every_steps: int = 1  # --video-every: a frame every k env steps (rendering is the cost)
    viewer_url: str | None = None  # --viewer rerun: each episode streamed live to this rerun viewer
    # --ray-address: run the episodes on this Ray cluster (auto, HOST:PORT, ray://HOST:PORT); the
    # number of actors is ``workers`` (0: one per CPU of the cluster)
    ray_address: str | None = None

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))


# --record: an mp4 per episode (evaluation/video.py), an .rrd per episode (evaluation/rerun_log.py),
# a LeRobot dataset of the episodes (evaluation/lerobot_dataset.py)
RECORD_KINDS: tuple[str, ...] = ("video", "rerun", "lerobot")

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


def policy_label(spec: PolicySpec) -> str:
    """The policy part of an ``EpisodeKey``: which configured policy ran (not the object's name)."""
    if spec.kind == "replay":
        return f"replay:{spec.replay_path}"
    if spec.kind == "module":
        return f"module:{spec.factory}"
    if spec.kind == "scripted":
        return "scripted"
    return f"{spec.kind}@{spec.host}:{spec.resolved_port}"


def coach_label(spec: str | CoachSpec, stage: str) -> str:
    """The coach part of an ``EpisodeKey``: the configured kind, ``"none"`` in the baseline stage."""
    if stage != Stage.ADAPTOR:
        return "none"
    return spec if isinstance(spec, str) else spec.kind


def episode_keys(cfg: EvalConfig) -> list[EpisodeKey]:
    """Every episode of ``cfg`` in run order: task, stage, seed (the order the jobs are queued in)."""
    label = policy_label(cfg.policy)
    return [
        EpisodeKey(task, stage, label, coach_label(cfg.coach, stage), float(cfg.severity), seed)
        for task in cfg.tasks
        for stage in cfg.stages
        for seed in cfg.seeds
    ]


class _EnvCache:
    """At most one env per process, kept across episodes; rebuilt when the task (or rendering)
    changes. One env only, so two rendering envs never share a process (EGL contexts)."""

    def __init__(self) -> None:
        self.key: tuple[str, bool] | None = None
        self.env: Env | None = None
        self.builds = 0  # how many envs this process built (tests check the reuse)

    def get(self, task: str, render: bool) -> Env:
        if self.env is not None and self.key == (task, render):
            return self.env
        self.close()
        self.env = make_env(task, render=render)
        self.key = (task, render)
        self.builds += 1
        return self.env

    def close(self) -> None:
        env, self.env, self.key = self.env, None, None
        if env is not None:
            env.close()


_WORKER_ENVS: _EnvCache | None = None  # the pool worker's own cache (set by _init_worker)


def _needs_render(cfg: EvalConfig, stage: str) -> bool:
    coach_images = stage == Stage.ADAPTOR and _coach_needs_images(cfg.coach)
    # rendering costs time: only when a video, a rerun recording or a live view is asked for
    frames = any(k in cfg.record for k in RECORD_KINDS) or cfg.viewer_url is not None
    return cfg.protocol.frame_every_steps > 0 or coach_images or cfg.policy.needs_images or frames


def _save_trace(path: Path, trace: dict) -> None:
    """Write a trace ``.npz`` via a temporary file and a rename: a kill mid-write never leaves a
    truncated trace behind a record the journal holds."""
    save_npz(path, {k: np.asarray(v, dtype=str if k == "phase" else None) for k, v in trace.items()})


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """A compressed ``.npz`` written via a temporary file, fsync and a rename (never half-written)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def tick_log_path(trace_path: str | os.PathLike) -> Path:
    """Where the tick log of the trace at ``trace_path`` goes: ``X.npz`` -> ``X.ticks.npz`` beside it."""
    p = Path(trace_path)
    return p.with_name(f"{p.stem}.ticks.npz")


def save_tick_log(path: str | os.PathLike, ticks: dict[str, np.ndarray], ticks_per_step: int) -> None:
    """The physics-rate log (``protocol.TickLog``: float32 rows) and its ticks per env step."""
    save_npz(path, {**ticks, "ticks_per_step": np.asarray(ticks_per_step)})


def _run_one(
    task: str, stage: str, seed: int, cfg: EvalConfig, trace_dir: str | None, envs: _EnvCache
) -> dict:
    """One episode on the process's cached env; returns its record (trace written when asked)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    env = envs.get(task, _needs_render(cfg, stage))
    policy = make_policy(cfg.policy, task, cfg.severity, env)
    coach = make_coach(cfg.coach, task, seed) if stage == Stage.ADAPTOR else None
    name = f"{task}_{stage}_{seed}"
    recording = EpisodeRecording(
        tick_log=cfg.tick_log and bool(trace_dir), video_every_steps=cfg.video_every_steps
    )
    video = rerun = None
    if trace_dir and "video" in cfg.record:
        from compliantvla.evaluation.video import EpisodeVideo

        video = EpisodeVideo(
            Path(trace_dir).parent / "videos" / f"{name}.mp4",
            fps=env.task.control_hz / cfg.video_every_steps,  # video time = episode time
            force_limit_n=cfg.protocol.force_limit_n,
            title=f"{task} {stage} seed {seed}",
        )
    rrd = trace_dir is not None and "rerun" in cfg.record
    if rrd or cfg.viewer_url is not None:
        from compliantvla.evaluation.rerun_log import EpisodeRerun

        rerun = EpisodeRerun(
            Path(trace_dir).parent / "rerun" / f"{name}.rrd" if rrd and trace_dir else None,
            viewer_url=cfg.viewer_url,
            name=f"{task} {stage} seed {seed}",
            force_limit_n=cfg.protocol.force_limit_n,
        )
    recording.video = fan_out([s for s in (video, rerun) if s is not None])
    lerobot = None
    if trace_dir and "lerobot" in cfg.record:  # every step's images for the dataset, one render for all
        from compliantvla.evaluation.lerobot_dataset import LeRobotFrames

        lerobot = recording.video = LeRobotFrames(recording.video, cfg.video_every_steps)
        recording.video_every_steps = 1
    try:
        record, trace, _ = run_episode(env, policy, stage, seed, coach, cfg.protocol, recording)
    except BaseException:
        for sink in (video, rerun):
            if sink is not None:
                sink.abort()
        raise
    finally:
        if hasattr(policy, "close"):
            policy.close()  # network clients: one connection per episode
    if video is not None:
        video.close()
    if rerun is not None:
        rerun.finish(trace)  # the steps no frame came for (--video-every, no rendering) from the trace
    record["severity"] = cfg.severity
    if trace_dir:
        trace_path = Path(trace_dir) / f"{name}.npz"
        _save_trace(trace_path, trace)
        if recording.tick_log:
            save_tick_log(tick_log_path(trace_path), recording.ticks, env.task.ticks_per_step)
        if lerobot is not None:
            from compliantvla.evaluation.lerobot_dataset import bundle_path

            lerobot.save(bundle_path(Path(trace_dir).parent, name), trace, record, env)
    return record


def _worker_job(
    task: str, stage: str, seed: int, cfg: EvalConfig, trace_dir: str | None
) -> tuple[dict, int, int]:
    """A pool job: one episode on the worker's kept env; returns (record, worker pid, envs the
    worker has built so far)."""
    global _WORKER_ENVS
    if _WORKER_ENVS is None:  # a pool made without _init_worker
        _WORKER_ENVS = _EnvCache()
    return _run_one(task, stage, seed, cfg, trace_dir, _WORKER_ENVS), os.getpid(), _WORKER_ENVS.builds


def _run_block(
    task: str,
    stage: str,
    seeds: list[int],
    cfg: EvalConfig,
    trace_dir: str | None,
    on_episode: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Episodes of one (task, stage) on one env instance, built once and closed at the end."""
    envs = _EnvCache()
    out = []
    try:
        for seed in seeds:
            out.append(_run_one(task, stage, seed, cfg, trace_dir, envs))
            if on_episode:
                on_episode(out[-1])
    finally:
        envs.close()
    return out


# Record fields that hold wall time or wall-clock counters: they differ between any two runs of
# the same episodes (compare records without them, e.g. --workers 1 against --workers 2).
TIMING_KEYS = frozenset(
    {
        "wall_s",
        "env_step_rate_hz",
        "policy_latency_mean_s",
        "policy_latency_max_s",
        "stall_wait_s",
        "stall_wait_max_s",
        "first_chunk_wait_s",
        "coach_stats",
        "advice_log",
    }
)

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


def _init_worker(parent_pid: int) -> None:
    """Pool-worker initializer: exit with the parent, and one env cache kept for the worker's life
    (closed when the pool shuts the worker down)."""
    global _WORKER_ENVS
    _exit_with_parent(parent_pid)
    _WORKER_ENVS = _EnvCache()
    # multiprocessing runs these finalizers on a worker's normal exit (atexit does not run there)
    Finalize(None, _WORKER_ENVS.close, exitpriority=10)


def load_trace(path: str | os.PathLike) -> dict:
    """A trace ``.npz`` (``plots.load_trace``: a truncated file is a one-line ``ValueError``)."""
    from compliantvla.evaluation.plots import load_trace as read_trace

    return read_trace(path)


def run_eval(
    cfg: EvalConfig,
    out_dir: str | os.PathLike | None = None,
    on_episode: Callable[[dict], None] | None = None,
    journal: EpisodeJournal | None = None,
    stats: dict | None = None,
) -> list[dict]:
    """Run every (task, stage, seed) episode of ``cfg``; returns the records run now, in task, seed,
    stage order.

    ``journal``: episodes it already holds are skipped, each new record is appended (fsync-ed) the
    moment it is back, before ``on_episode`` sees it. ``stats`` (a dict) receives ``env_builds``: how
    many envs were built in all (one per process and task when they are kept, as they should be).
    """
    validate_tasks(cfg.tasks)
    trace_dir = None
    if out_dir is not None:
        trace_dir = str(Path(out_dir) / "traces")
        Path(trace_dir).mkdir(parents=True, exist_ok=True)
    done = journal.done if journal is not None else frozenset()
    jobs = [k for k in episode_keys(cfg) if k not in done]
    records: list[dict] = []

    def finished(key: EpisodeKey, rec: dict) -> None:
        if journal is not None:
            journal.append(key, rec)
        records.append(rec)
        if on_episode:
            on_episode(rec)

    builds = 0
    if cfg.ray_address is not None and jobs:
        from compliantvla.evaluation.ray_pool import run_on_ray

        builds = run_on_ray(cfg, jobs, trace_dir, finished)
    elif cfg.workers <= 1 or len(jobs) <= 1:
        envs = _EnvCache()
        try:
            for key in jobs:
                finished(key, _run_one(key.task, key.stage, key.seed, cfg, trace_dir, envs))
        finally:
            builds = envs.builds
            envs.close()
    else:
        # One episode per job keeps the workers balanced and the progress live; each worker keeps
        # its env across jobs (_init_worker), so an env is built once per worker and task.
        worker_builds: dict[int, int] = {}
        with ProcessPoolExecutor(
            max_workers=min(cfg.workers, len(jobs)), initializer=_init_worker, initargs=(os.getpid(),)
        ) as pool:
            futs = {pool.submit(_worker_job, k.task, k.stage, k.seed, cfg, trace_dir): k for k in jobs}
            for fut in as_completed(futs):
                rec, pid, n_built = fut.result()
                worker_builds[pid] = max(n_built, worker_builds.get(pid, 0))
                finished(futs[fut], rec)
        builds = sum(worker_builds.values())
    if stats is not None:
        stats["env_builds"] = builds
    order = {t: i for i, t in enumerate(cfg.tasks)}
    records.sort(key=lambda r: (order[r["task"]], r["seed"], STAGES.index(r["stage"])))
    return records
