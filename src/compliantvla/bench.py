"""``compliantvla bench``: the 1 kHz path's cost, each figure beside its baseline measured in the same run.

These machines are noisy, so no figure is an absolute time: each is a ratio to a baseline measured
interleaved with it (same process, same states, alternating repeats), with a target (issue 15):

=====================  =========================================  ================================
figure                 value / baseline                           target
=====================  =========================================  ================================
``vic_tick``           adaptor tick (gains, Lambda, law, null      <= 0.5
                       space, limits) / one mj_step, R2 scene
``vic_tick_p99``       the tick's p99 / its median                 <= 2
``state_read``         state read (J, M, bias, wrench) / mj_step   <= 0.5
``closed_loop``        closed-loop ticks/s (physics, state, VIC,   >= 0.67
                       monitor, adaptor bookkeeping) / bare
                       physics ticks/s replaying its torques
``libero_env_steps``   adaptor-stage env steps/s / baseline-stage  >= 0.9
                       (LIBERO T4, no rendering)
``maniskill_env_steps`` the same on ManiSkill T1                   >= 0.9
``slow_coach_tick_p99`` tick p99 with a 3 s coach / with an         <= 1.05
                       instant one (realtime pacing, R2)
``slow_coach_throughput`` env steps/s with the 3 s coach / instant  >= 0.95
``eval_workers``       episodes/s with ``--workers 2`` / 1         >= 1.7
=====================  =========================================  ================================

``--json`` prints a list of objects ``name, value, unit, baseline_value, ratio, target_ratio,
higher_is_better, ok`` (plus ``baseline``, ``samples``, ``note``); ``value`` and ``baseline_value``
are the medians of the raw samples, so anyone can recompute the ratio. A backend that is not
installed gives ``ok: false`` with a note. Set OPENBLAS_NUM_THREADS=1 (threaded BLAS gives multi-ms
spikes on 7x7 work); ``cli.cmd_bench`` does.
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "FIGURE_NAMES",
    "Figure",
    "format_table",
    "run_bench",
    "run_tick_benchmark",
]


@dataclass
class Figure:
    """One measured figure: ``value`` against ``baseline_value`` (medians of raw samples)."""

    name: str
    value: float
    unit: str
    baseline_value: float
    baseline: str  # what the baseline is
    target_ratio: float
    higher_is_better: bool
    samples: int = 0
    note: str = ""

    @property
    def ratio(self) -> float:
        return self.value / self.baseline_value if self.baseline_value else math.nan

    @property
    def ok(self) -> bool:
        r = self.ratio
        if not math.isfinite(r):
            return False
        return r >= self.target_ratio if self.higher_is_better else r <= self.target_ratio

    def as_json(self) -> dict:
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "name": self.name,
            "value": num(self.value),
            "unit": self.unit,
            "baseline_value": num(self.baseline_value),
            "ratio": num(self.ratio),
            "target_ratio": self.target_ratio,
            "higher_is_better": self.higher_is_better,
            "ok": self.ok,
            "baseline": self.baseline,
            "samples": self.samples,
            "note": self.note,
        }


def _unavailable(name: str, unit: str, target: float, higher: bool, why: str) -> Figure:
    return Figure(name, math.nan, unit, math.nan, "", target, higher, 0, why)


# --- the R2 tick: VIC, state read, mj_step ----------------------------------------------------------


def _r2_adaptor(seed: int):
    from compliantvla.adaptor import Adaptor, AdaptorConfig
    from compliantvla.coach.base import CoachInput
    from compliantvla.coach.rules import RuleCoach
    from compliantvla.envs.mujoco.r2_wipe import WipeBoard

    env = WipeBoard(render=False)
    env.reset(seed)
    adaptor = Adaptor(RuleCoach(), env.task.impedance_range, AdaptorConfig().for_task(env.task))
    s = env.robot_state()

    def make_input() -> CoachInput:
        return CoachInput(
            s.time_s,
            env.task.instruction,
            s.wrench_base_n.copy(),
            np.zeros(3),
            False,
            np.zeros(3),
            env.task.impedance_range,
        )

    adaptor.reset(s, make_input)
    return env, adaptor


def tick_samples(ticks: int = 5000, seed: int = 0) -> dict[str, np.ndarray]:
    """Per-tick seconds of the state read, the adaptor tick and mj_step, interleaved on R2 under
    random rows (the arm presses on and wipes the board): ``state``, ``vic``, ``step``; then
    ``vic_reference``: the readable tick replayed on the same states in a second pass (run between
    the ticks it would evict the compiled tick's caches and slow it)."""
    import copy

    env, adaptor = _r2_adaptor(seed)
    rng = np.random.default_rng(seed)
    out = {k: np.empty(ticks) for k in ("state", "vic", "step", "vic_reference")}
    s = env.robot_state()
    rows: dict[int, tuple] = {}  # tick -> (state, row) where a row was set
    states = []
    try:
        for i in range(ticks):
            if i % env.ticks_per_step == 0:
                row = np.concatenate([rng.normal(0, 0.2, 3), np.zeros(3), [1.0]])
                rows[i] = (copy.deepcopy(s), row)
                adaptor.set_action(s, row)
            t0 = time.perf_counter()
            s = env.robot_state()
            t1 = time.perf_counter()
            tau = adaptor.tick(s)
            t2 = time.perf_counter()
            env.apply(tau, 1.0)
            env.tick()
            t3 = time.perf_counter()
            out["state"][i], out["vic"][i], out["step"][i] = t1 - t0, t2 - t1, t3 - t2
            if adaptor.compiled:
                states.append(copy.deepcopy(s))
    finally:
        env.close()
    if not adaptor.compiled:
        out["vic_reference"][:] = out["vic"]
        return out
    env, reference = _r2_adaptor(seed)  # the same start, on the readable tick
    env.close()
    reference.compiled = False
    for i, st in enumerate(states):
        if i in rows:
            reference.set_action(*rows[i])
        t0 = time.perf_counter()
        reference.tick(st)
        out["vic_reference"][i] = time.perf_counter() - t0
    return out


def tick_figures(ticks: int = 5000, seed: int = 0) -> tuple[list[Figure], str]:
    """``vic_tick``, ``vic_tick_p99``, ``state_read`` and a line on the compiled tick's speed-up."""
    from compliantvla import kernels

    x = tick_samples(ticks, seed)
    us = {k: v * 1e6 for k, v in x.items()}
    step = float(np.median(us["step"]))
    vic = float(np.median(us["vic"]))
    path = "compiled" if kernels.use_compiled() else "reference"
    figs = [
        Figure("vic_tick", vic, "us", step, "one mj_step (R2)", 0.5, False, ticks, f"the {path} tick"),
        Figure(
            "vic_tick_p99",
            float(np.percentile(us["vic"], 99)),
            "us",
            vic,
            "the tick's median",
            2.0,
            False,
            ticks,
        ),
        Figure(
            "state_read",
            float(np.median(us["state"])),
            "us",
            step,
            "one mj_step (R2)",
            0.5,
            False,
            ticks,
            path,
        ),
    ]
    ref = float(np.median(us["vic_reference"]))
    info = f"reference tick (readable numpy) {ref:.1f} us: the {path} tick is {ref / vic:.1f}x faster"
    return figs, info


def run_tick_benchmark(ticks: int = 5000, seed: int = 0) -> dict:
    """The R2 tick figures as a dict (``benchmarks/tick_timing.py``); prints them."""
    figs, info = tick_figures(ticks, seed)
    print(format_table(figs))
    print(info)
    return {f.name: f.as_json() for f in figs}


# --- closed loop vs bare physics ---------------------------------------------------------------------


def _random_rows(n: int, seed: int, gripper: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = np.zeros((n, 7))
    rows[:, :3] = rng.normal(0.0, 0.2, (n, 3))
    rows[:, 6] = gripper
    return rows


def closed_loop_figure(steps: int = 60, repeats: int = 3, seed: int = 0) -> Figure:
    """R2's protocol loop (``EpisodeStepper.step``, adaptor stage, the rule coach) vs a bare
    physics loop replaying the same torques on the same scene (same contacts, same trajectory)."""
    from compliantvla.coach.rules import RuleCoach
    from compliantvla.envs.mujoco.r2_wipe import WipeBoard
    from compliantvla.evaluation.protocol import EpisodeStepper, ProtocolConfig

    env = WipeBoard(render=False)
    rows = _random_rows(steps, seed, 1.0)
    ep = EpisodeStepper(env, "adaptor", RuleCoach(), ProtocolConfig(max_env_steps=steps))
    taus: list[np.ndarray] = []
    apply = env.apply

    def recording_apply(tau: np.ndarray, gripper: float) -> None:
        taus.append(np.array(tau))
        apply(tau, gripper)

    loop_s, bare_s = [], []
    fused = env.fuse_ticks
    try:
        # the torques to replay, from an untimed pass of the per-tick loop: an ``apply`` replaced on
        # the instance is called every tick (the compiled loop writes MuJoCo's ctrl itself, with
        # the same torques: tests/test_fused_ticks.py)
        ep.reset(seed)  # its settling ticks are neither timed nor replayed
        env.apply = recording_apply
        for row in rows:
            ep.step(row)
        ep.adaptor.runner.finish(env.robot_state().time_s)
        del env.apply  # the class's own again: the timed passes run as an eval does
        for _ in range(repeats):
            ep.reset(seed)
            t0 = time.perf_counter()
            for row in rows:
                ep.step(row)
            loop_s.append(time.perf_counter() - t0)
            ep.adaptor.runner.finish(env.robot_state().time_s)
            env.reset(seed)
            t0 = time.perf_counter()
            for tau in taus:
                apply(tau, 1.0)
                env.tick()
            bare_s.append(time.perf_counter() - t0)
    finally:
        env.__dict__.pop("apply", None)
        env.close()
    ticks = len(taus)
    return Figure(
        "closed_loop",
        ticks / float(np.median(loop_s)),
        "ticks/s",
        ticks / float(np.median(bare_s)),
        "bare physics replaying the loop's torques (R2)",
        0.67,
        True,
        repeats,
        f"{steps} env steps = {ticks} ticks per pass; "
        + ("ticks in compiled calls (fused)" if fused else "one Python call per step of a tick"),
    )


# --- LIBERO / ManiSkill: adaptor-stage vs baseline-stage env steps per second ------------------------


def backend_figure(name: str, task: str, steps: int = 30, repeats: int = 2, seed: int = 0) -> Figure:
    """Env steps/s of the adaptor stage vs the baseline stage on ``task``, the same rows, no rendering."""
    from compliantvla.coach.rules import RuleCoach
    from compliantvla.evaluation.protocol import EpisodeStepper, ProtocolConfig
    from compliantvla.evaluation.runner import make_env

    try:
        env = make_env(task, render=False)
    except ImportError as err:
        return _unavailable(name, "env steps/s", 0.9, True, f"{task}: {err}")
    rows = _random_rows(steps, seed, -1.0)
    rows[:, :3] *= 0.5  # a gentle wander: the arm stays clear of the joint limits in both stages
    cfg = ProtocolConfig(max_env_steps=steps)
    rates: dict[str, list[float]] = {"baseline": [], "adaptor": []}
    try:
        for _ in range(repeats):
            for stage in ("baseline", "adaptor"):
                ep = EpisodeStepper(env, stage, RuleCoach() if stage == "adaptor" else None, cfg)
                ep.reset(seed)
                t0 = time.perf_counter()
                for row in rows:
                    ep.step(row)
                rates[stage].append(steps / (time.perf_counter() - t0))
                if ep.adaptor is not None:
                    ep.adaptor.runner.finish(env.robot_state().time_s)
    finally:
        env.close()
    return Figure(
        name,
        float(np.median(rates["adaptor"])),
        "env steps/s",
        float(np.median(rates["baseline"])),
        f"the baseline stage on {task}",
        0.9,
        True,
        repeats,
        f"{task}, {steps} env steps per pass, no rendering",
    )


# --- a slow coach vs an instant one, realtime pacing ------------------------------------------------


class SlowCoach:
    """The rule coach's advice after ``delay_s`` of wall time (a hosted VLM's latency)."""

    def __init__(self, delay_s: float) -> None:
        from compliantvla.coach.rules import RuleCoach

        self.delay_s = delay_s
        self.inner = RuleCoach()
        self.name = f"slow{delay_s:g}s"
        self.needs_images = False
        self._stop = threading.Event()

    def reset(self) -> None:
        self.inner.reset()

    def advise(self, inp):
        self._stop.wait(self.delay_s)
        return self.inner.advise(inp)

    def release(self) -> None:
        self._stop.set()


def _paced_run(coach, steps: int, seed: int) -> tuple[np.ndarray, float]:
    """(per-tick seconds, env steps per wall second) of one R2 episode (``run_episode``, the
    stand-in, realtime pacing): ``Adaptor.tick`` is timed by a wrapper for the run's length."""
    from compliantvla.adaptor import Adaptor
    from compliantvla.envs.mujoco.r2_wipe import WipeBoard
    from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
    from compliantvla.policies.scripted.registry import stand_in

    env = WipeBoard(render=False)
    tick = Adaptor.tick
    ticks: list[float] = []

    def timed_tick(self, s):
        t0 = time.perf_counter()
        tau = tick(self, s)
        ticks.append(time.perf_counter() - t0)
        return tau

    Adaptor.tick = timed_tick
    try:
        # the coach's timeout above the episode: one request stays in flight, as a slow VLM's would
        cfg = ProtocolConfig(realtime=True, max_env_steps=steps)
        cfg = replace(cfg, adaptor=replace(cfg.adaptor, coach_timeout_s=120.0))
        rec, _, _ = run_episode(env, stand_in("R2", 0.0), "adaptor", seed, coach, cfg)
    finally:
        Adaptor.tick = tick
        env.close()
    return np.asarray(ticks), rec["steps"] / rec["wall_s"]


def slow_coach_figures(
    steps: int = 60, repeats: int = 2, delay_s: float = 3.0, seed: int = 0
) -> list[Figure]:
    """Tick p99 and throughput of R2 episodes paced at 20 Hz with a ``delay_s`` coach vs an instant one."""
    from compliantvla.coach.rules import RuleCoach

    p99 = {"slow": [], "instant": []}
    rate = {"slow": [], "instant": []}
    for _ in range(repeats):
        for kind in ("instant", "slow"):
            coach = RuleCoach() if kind == "instant" else SlowCoach(delay_s)
            try:
                ticks, r = _paced_run(coach, steps, seed)
            finally:
                if kind == "slow":
                    coach.release()
            p99[kind].append(float(np.percentile(ticks, 99)) * 1e6)
            rate[kind].append(r)
    note = f"R2, {steps} env steps paced at 20 Hz, coach replying after {delay_s:g} s vs at once"
    figures = (
        ("slow_coach_tick_p99", p99, "us", 1.05, False),
        ("slow_coach_throughput", rate, "env steps/s", 0.95, True),
    )
    return [
        Figure(name, float(np.median(x["slow"])), unit, float(np.median(x["instant"])),
               "the same with an instant coach", target, higher, repeats, note)
        for name, x, unit, target, higher in figures
    ]  # fmt: skip


# --- eval --workers 2 vs 1 ---------------------------------------------------------------------------


def workers_figure(
    tasks: tuple[str, ...] = ("R1", "R2"), episodes: int = 20, max_steps: int = 400, workers: int = 2
) -> Figure:
    """Episodes per second of ``compliantvla eval --workers N`` vs ``--workers 1``, each run as the
    command a user types (its own process: start-up, imports and the kernels' load counted in both),
    MuJoCo scenes, both stages, no plots. The two runs' records must be equal, timings aside.

    (Timing both inside one process measured 1.3-1.5x: the pool then forks a parent that has just
    run the whole serial suite.)"""
    import json
    import subprocess
    import sys

    from compliantvla.evaluation.runner import TIMING_KEYS

    n = len(tasks) * 2 * episodes
    walls, records = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for w in (1, workers):
            out = os.path.join(tmp, f"w{w}")
            cmd = [sys.executable, "-m", "compliantvla.cli", "eval", "--tasks", ",".join(tasks)]
            cmd += ["--episodes", str(episodes), "--seed", "0", "--max-steps", str(max_steps)]
            cmd += ["--workers", str(w), "--no-plots", "--out", out]
            t0 = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True)
            walls.append(time.perf_counter() - t0)
            if done.returncode != 0:
                why = (done.stderr.strip().splitlines() or ["no output"])[-1]
                return _unavailable("eval_workers", "episodes/s", 1.7, True, f"eval failed: {why}")
            with open(os.path.join(out, "results.json")) as f:
                eps = json.load(f)["episodes"]
            records.append([{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in eps])
    same = records[0] == records[1]
    ceiling = parallel_ceiling(workers)
    return Figure(
        "eval_workers",
        n / walls[1] if same else math.nan,
        "episodes/s",
        n / walls[0],
        "--workers 1",
        1.7,
        True,
        1,
        f"compliantvla eval --tasks {','.join(tasks)} --episodes {episodes} --max-steps {max_steps}: "
        f"{n} episodes, {walls[0]:.1f} s vs {walls[1]:.1f} s, {os.cpu_count()} CPUs"
        + ("" if same else "; the record sets DIFFER")
        + f"; this machine's ceiling ({workers} copies of one CPU-bound loop at once / one): {ceiling:.2f}x",
    )


_BUSY_LOOP = "import math\ns = 0.0\nfor i in range(6_000_000):\n    s += math.sqrt(i + s % 7)\n"


def parallel_ceiling(copies: int = 2) -> float:
    """Throughput of ``copies`` processes running the same pure-Python loop at once over one alone:
    what the machine gives parallel work (a VM's cores share more than a real box's do)."""
    import subprocess
    import sys

    def wall(n: int) -> float:
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", _BUSY_LOOP]) for _ in range(n)]
        for p in procs:
            p.wait()
        return time.perf_counter() - t0

    one = wall(1)
    return copies * one / wall(copies)


# --- all of them -------------------------------------------------------------------------------------

FIGURE_NAMES = (
    "vic_tick",
    "vic_tick_p99",
    "state_read",
    "closed_loop",
    "libero_env_steps",
    "maniskill_env_steps",
    "slow_coach_tick_p99",
    "slow_coach_throughput",
    "eval_workers",
)


def run_bench(
    only: Iterable[str] | None = None,
    ticks: int = 5000,
    quick: bool = False,
    log: Callable[[str], None] | None = None,
) -> tuple[list[Figure], list[str]]:
    """Measure the figures named in ``only`` (default: all); returns them and info lines.

    ``quick``: fewer samples (a smoke run, not figures to publish).
    """
    want = set(FIGURE_NAMES if only is None else only)
    unknown = want - set(FIGURE_NAMES)
    if unknown:
        raise ValueError(
            f"unknown figure(s) {', '.join(sorted(unknown))}; expected {', '.join(FIGURE_NAMES)}"
        )
    say = log or (lambda _line: None)
    figs: list[Figure] = []
    info: list[str] = []
    if want & {"vic_tick", "vic_tick_p99", "state_read"}:
        say("R2 tick ...")
        got, line = tick_figures(1000 if quick else ticks)
        figs += [f for f in got if f.name in want]
        info.append(line)
    if "closed_loop" in want:
        say("closed loop vs bare physics ...")
        figs.append(closed_loop_figure(steps=20 if quick else 60, repeats=2 if quick else 3))
    for name, task in (("libero_env_steps", "T4"), ("maniskill_env_steps", "T1")):
        if name in want:
            say(f"{task} adaptor vs baseline stage ...")
            figs.append(backend_figure(name, task, steps=10 if quick else 30, repeats=1 if quick else 2))
    if want & {"slow_coach_tick_p99", "slow_coach_throughput"}:
        say("3 s coach vs instant coach, realtime ...")
        # p99 of ~3000 ticks moves 20-40 % between runs on a shared 2-core box: the median of 5
        got = slow_coach_figures(steps=20 if quick else 60, repeats=1 if quick else 5)
        figs += [f for f in got if f.name in want]
    if "eval_workers" in want:
        say("eval --workers 2 vs 1 ...")
        # 20 seeds: a CPU-bound suite (with 4, start-up and the first scene build were 40 % of it)
        figs.append(workers_figure(episodes=1 if quick else 20, max_steps=40 if quick else 400))
    order = {n: i for i, n in enumerate(FIGURE_NAMES)}
    figs.sort(key=lambda f: order[f.name])
    return figs, info


def format_table(figs: list[Figure]) -> str:
    """The figures as a plain-text table, one per line."""
    lines = [f"{'figure':<22} {'value':>20} {'baseline':>20} {'ratio':>6} {'target':>8}  ok"]
    for f in figs:
        cmp = ">=" if f.higher_is_better else "<="
        val = "n/a" if not math.isfinite(f.value) else f"{f.value:.4g}"
        base = "n/a" if not math.isfinite(f.baseline_value) else f"{f.baseline_value:.4g}"
        ratio = "n/a" if not math.isfinite(f.ratio) else f"{f.ratio:.2f}"
        lines.append(
            f"{f.name:<22} {val:>8} {f.unit:<11} {base:>8} {f.unit:<11} {ratio:>6} {cmp} {f.target_ratio:<5g}"
            f"  {'yes' if f.ok else 'NO'}"
        )
        if f.note:
            lines.append(f"{'':<22}   {f.baseline or ''}{'; ' if f.baseline else ''}{f.note}")
    return "\n".join(lines)
