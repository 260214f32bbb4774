"""The ``compliantvla`` command line: eval, run, serve, coach, plot, report, bench.

Errors a user can act on (a bad id, value or path, a server that is not up, a missing environment
variable) end as one line on stderr, ``compliantvla <subcommand>: <what>``, with exit code 2 (bad
arguments, values, paths) or 1 (runtime failures: a server down, every episode in error, a coach
that never answered); never a traceback. ``--debug`` (or ``COMPLIANTVLA_DEBUG=1``) re-raises them.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import numpy as np

from compliantvla import __version__
from compliantvla.cli_record import add_record_parser
from compliantvla.coach.factory import COACH_KINDS
from compliantvla.config_cli import Configs, add_knob_args, config_meta, explicit_dests, resolve
from compliantvla.formats import APPROACH_GATES, STAGES, Stage
from compliantvla.robots.cli_franka import add_robot_run_args, add_robot_sim_parser
from compliantvla.tasks import TASK_IDS

if TYPE_CHECKING:
    from compliantvla.evaluation.journal import EpisodeJournal
    from compliantvla.policies.factory import PolicySpec


class UserError(Exception):
    """A mistake the user can fix: ``main`` prints it as one line and exits with ``code``
    (2: a bad argument, value or path; 1: a runtime failure such as a server that is not up)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


_TASK_LIST = ", ".join(TASK_IDS)
_KNOBS_USAGE = "%(prog)s [flags below] [--SECTION.FIELD VALUE ...] [--config FILE]"
_KNOBS_HELP = (
    "Every config knob is also a flag --SECTION.FIELD (the field's name, - for _) and a key of a "
    "--config file; the hand-written flags above the groups set the knobs named in their help. "
    f"Known tasks: {_TASK_LIST}."
)


class _HelpFormatter(argparse.HelpFormatter):
    """Help with each hand-written flag's default (not where it is None/off, or the text says)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        shown_already = "default" in text or any(default is v for v in (None, False, argparse.SUPPRESS))
        if action.option_strings and not shown_already:
            shown = ",".join(f"{v:g}" for v in default) if isinstance(default, tuple) else default
            text += f" (default: {shown})".replace("%", "%%")
        return text


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (the usage stays behind ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {_one_line(message)} (see {self.prog} --help)\n")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# a path the user named is missing, in the way, or not theirs: exit 2 (other OSErrors: 1)
_PATH_ERRORS = (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)


def _user_error(err: BaseException) -> tuple[int, str] | None:
    """(exit code, one-line message) for an error the user can act on; None for a bug."""
    if isinstance(err, UserError):
        return err.code, _one_line(err)
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        return (2 if isinstance(err, _PATH_ERRORS) else 1), f"{err.strerror}: {err.filename}"
    if isinstance(err, FileNotFoundError):
        return 2, _one_line(err)
    if isinstance(err, ValueError):  # bad values (parsers, config checks), also a bad file's content
        return 2, _one_line(err)
    if isinstance(err, ConnectionError | TimeoutError) or type(err).__name__ == "CoachReplyError":
        return 1, _one_line(err)
    if isinstance(err, ImportError) and err.name is not None:  # an optional extra that is missing
        return 1, _one_line(err)
    return None


def _tasks(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _int_at_least(lo: int):
    """An argparse type: a whole number >= ``lo``, else a one-line error saying so."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = lo - 1
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {lo}, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1)
_nonnegative_int = _int_at_least(0)


def _out_dir(text: str, flag: str = "--out") -> Path:
    """The output folder, created; a path that is a file is the user's to fix, not a traceback."""
    out = Path(text)
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            raise UserError(f"{flag} {text}: {parent} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _configs(args: argparse.Namespace) -> Configs:
    """The effective protocol/adaptor, coach and policy configs of ``eval``/``run``: the dataclass
    defaults, the ``--config`` file, the hand-written flags and the ``--section.field`` flags
    (``config_cli.resolve``; built once per namespace, a bad value is a one-line error)."""
    cfgs = getattr(args, "configs", None)
    if cfgs is None:
        if not args.force_limit > 0:  # before the file: the flag's own message, as always
            raise UserError(f"--force-limit must be > 0 N, got {args.force_limit:g}")
        cfgs = args.configs = resolve(args, getattr(args, "given", set()))
    return cfgs


def _severities(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        vals = ()
    if not vals or any(not v >= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"severity must be one or more numbers >= 0, got {text!r}")
    return vals


def _impedance_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX in N/m, got {text!r}") from None
    if not (0 < lo <= hi):
        raise argparse.ArgumentTypeError(f"need 0 < MIN <= MAX, got {text!r}")
    return lo, hi


RECORD_KINDS = ("video", "rerun", "lerobot")  # --record (evaluation/runner.py RECORD_KINDS)
VIEWERS = ("rerun",)  # --viewer (evaluation/rerun_log.py)


def _record_kinds(text: str) -> tuple[str, ...]:
    """``--record video[,...]``: what each episode saves beyond its trace."""
    kinds = tuple(dict.fromkeys(v.strip() for v in text.split(",") if v.strip()))
    bad = [k for k in kinds if k not in RECORD_KINDS]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(f"expected some of {', '.join(RECORD_KINDS)}, got {text!r}")
    return kinds


def _check_recording(args: argparse.Namespace) -> None:
    """``--record video`` needs OpenCV, ``--record rerun`` and ``--viewer rerun`` rerun-sdk: say so
    in one line before any episode runs."""
    if "video" in args.record:
        from compliantvla.evaluation.video import VideoUnavailableError, require_cv2

        try:
            require_cv2()
        except VideoUnavailableError as err:
            raise UserError(str(err), code=1) from None
    if "rerun" in args.record or _wants_viewer(args):
        from compliantvla.evaluation.rerun_log import RerunUnavailableError, require_rerun

        try:
            require_rerun("--record rerun" if "rerun" in args.record else "--viewer rerun")
        except RerunUnavailableError as err:
            raise UserError(str(err), code=1) from None
    if "lerobot" in args.record:  # the lerobot extra (evaluation/lerobot_dataset.py)
        from compliantvla.evaluation.lerobot_dataset import LeRobotUnavailableError, import_lerobot

        try:
            import_lerobot()
        except LeRobotUnavailableError as err:
            raise UserError(str(err), code=1) from None


def _wants_viewer(args: argparse.Namespace) -> bool:
    return getattr(args, "viewer", None) is not None or getattr(args, "viewer_url", None) is not None


def _viewer_url(args: argparse.Namespace) -> str | None:
    """Where episodes stream live (``--viewer rerun``): ``--viewer-url``, else a viewer spawned now
    (once for the whole run; pool workers and Ray actors connect to it); None without ``--viewer``."""
    if not _wants_viewer(args):
        return None
    if args.viewer_url:
        from compliantvla.evaluation.rerun_log import probe_viewer

        probe_viewer(args.viewer_url)  # nothing there: one line now, not a stalled flush per episode
        return args.viewer_url
    from compliantvla.evaluation.rerun_log import RerunUnavailableError, spawn_viewer

    try:
        return spawn_viewer()
    except RerunUnavailableError as err:
        raise UserError(str(err), code=1) from None


def _add_protocol_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--severity",
        type=_severities,
        default=(1.0,),
        help="stand-in imperfection severity (0 = clean); eval takes a comma list for a robustness curve",
    )
    p.add_argument(
        "--coach",
        default="offline",
        choices=list(COACH_KINDS),
        help="coach for the adaptor stage: offline (the default offline coach), rules (v1), scenario (v2), "
        "openai (any OpenAI-compatible VLM server), replay (advice recorded in an earlier episode)",
    )
    p.add_argument("--coach-period", type=float, default=0.5, help="seconds between coach queries")
    p.add_argument(
        "--coach-timeout", type=float, default=5.0, help="seconds before a coach request is dropped"
    )
    p.add_argument(
        "--coach-grace",
        type=float,
        default=2.0,
        help="episode seconds without valid advice before the offline fallback coach answers",
    )
    p.add_argument("--coach-base-url", default=None, help="openai: server URL, e.g. http://localhost:8000/v1")
    p.add_argument("--coach-model", default=None, help="openai: model name (default gpt-4o-mini)")
    p.add_argument(
        "--coach-api-key-env",
        default=None,
        metavar="VAR",
        help="openai: environment variable holding the API key, sent to --coach-base-url (default: "
        "OPENAI_API_KEY, sent to api.openai.com only; the key is never written anywhere)",
    )
    p.add_argument(
        "--coach-mode", default="two_step", choices=["two_step", "combined"], help="openai: 2 prompts or 1"
    )
    p.add_argument("--coach-replay", default=None, help="replay: episode.json or results.json to play back")
    p.add_argument("--force-limit", type=float, default=30.0, help="force limit per axis [N]")
    p.add_argument(
        "--violation-rate",
        default="env",
        choices=["env", "physics"],
        help="sample rate of the 3-consecutive rule (the other verdict is recorded too)",
    )
    p.add_argument("--replan-steps", type=int, default=5, help="env steps each chunk runs open-loop")
    p.add_argument(
        "--lookahead-steps",
        type=int,
        default=None,
        help="network policies: request the next chunk this many env steps before the current one runs "
        "out (default: --replan-steps; 0: wait for each chunk synchronously)",
    )
    p.add_argument("--blend-steps", type=int, default=0, help="rows over which old and new chunk cross-fade")
    p.add_argument(
        "--policy",
        default="scripted",
        metavar="POLICY",
        help="scripted (the stand-in), openpi (Pi0/Pi0.5 server), openvla-oft (deploy.py server), rdt "
        "(RDT-1B behind `compliantvla serve`), replay:PATH (recorded chunks) or MODULE:FACTORY (your "
        "own policy: FACTORY() per episode, as `serve --policy` takes it)",
    )
    p.add_argument("--policy-host", default="127.0.0.1", help="policy server host")
    p.add_argument(
        "--policy-port", type=int, default=None, help="policy server port (openpi/rdt 8000, openvla-oft 8777)"
    )
    p.add_argument(
        "--policy-api-key-env",
        default=None,
        help="environment variable holding the policy server's API key (never written anywhere)",
    )
    p.add_argument("--policy-replay", default=None, help="replay: a .json/.npz chunk recording")
    p.add_argument(
        "--policy-connect-tries",
        type=_positive_int,
        default=5,
        help="network policies: connection attempts (backoff 0.5 s, doubling) before an episode fails",
    )
    p.add_argument(
        "--max-steps", type=_positive_int, default=None, help="override the task's time limit [env steps]"
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace env steps at wall-clock time (a VLM coach or remote policy keeps its real latency)",
    )
    p.add_argument(
        "--motion-target",
        action="store_true",
        help="adaptor: integrate the rows into an equilibrium target with a bounded lead and a 20 N "
        "contact force budget (motion.py; off by default, see docs/RESULTS.md)",
    )
    p.add_argument(
        "--impedance-range",
        type=_impedance_range,
        default=None,
        metavar="MIN,MAX",
        help="the coach's stiffness range [N/m] for every task instead of the task's, e.g. 400,600",
    )
    p.add_argument(
        "--approach-limit",
        nargs="?",
        const="command",
        default=None,
        choices=APPROACH_GATES,
        metavar="GATE",
        help="adaptor: brake the approach to the first-touch speed (ISO/TS 15066, F = v sqrt(k m)) "
        "where a touch is expected: 'proximity' (the wrist proximity sensor's gap along the motion) "
        "or 'command' (the coach's Approaching, slow rows; the bare flag); off by default, see "
        "docs/RESULTS.md",
    )
    p.add_argument(
        "--feedforward",
        action="store_true",
        help="with --motion-target: damp the velocity error against the target's ramp, not the velocity",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="knobs from a TOML file ([adaptor], [adaptor.approach], [protocol], [coach], [policy] "
        "tables of field = value), or JSON (the same nesting; a results.json or episode.json gives "
        "the config its run recorded); flags given override it",
    )
    p.add_argument(
        "--tick-log",
        action="store_true",
        help="keep each episode's physics-rate wrench, alpha and applied K (float32, compressed) "
        "beside its trace: traces/<task>_<stage>_<seed>.ticks.npz (eval), ticks.npz (run)",
    )
    p.add_argument(
        "--record",
        type=_record_kinds,
        default=(),
        metavar="KINDS",
        help="what else each episode saves, comma-separated: video (an mp4 of both cameras side by side "
        "with a force and stiffness overlay, a frame every --video-every env steps: "
        "videos/<task>_<stage>_<seed>.mp4 (eval), episode.mp4 (run)); rerun (a rerun .rrd: both cameras, "
        "wrench, K, D, alpha, phase, target vs actual pose on sim time: rerun/<task>_<stage>_<seed>.rrd "
        "(eval), episode.rrd (run)); lerobot (a LeRobot dataset of the episodes: both cameras, state, "
        "actions, wrench, K, D, phase, the coach's reasons at the env step rate: lerobot/ (eval and run)); "
        "all render the cameras, so they cost time; default: none",
    )
    p.add_argument(
        "--viewer",
        choices=list(VIEWERS),
        default=None,
        help="stream every episode live to a rerun viewer (spawned on port 9876 unless --viewer-url "
        "names a running one): the same entities as --record rerun; renders the cameras",
    )
    p.add_argument(
        "--viewer-url",
        default=None,
        metavar="URL",
        help="--viewer rerun: a running viewer or `rerun --serve-grpc` to connect to, e.g. "
        "rerun+http://127.0.0.1:9876/proxy (implies --viewer rerun; no viewer is spawned)",
    )
    p.add_argument(
        "--video-every",
        type=_positive_int,
        default=1,
        metavar="K",
        help="--record video: a frame every K env steps (rendering is the cost: ~90 ms a frame for "
        "both cameras on a CPU)",
    )
    add_knob_args(p)


def _meta(args: argparse.Namespace, extra: dict | None = None) -> dict:
    cfgs = _configs(args)
    protocol, adaptor = cfgs.protocol, cfgs.adaptor
    meta = {
        "compliantvla_version": __version__,
        "command": " ".join(sys.argv),
        "policy": _policy_description(cfgs.policy),
        "policy_config": cfgs.policy.describe(),
        "severity": list(args.severity) if len(args.severity) > 1 else args.severity[0],
        "coach": cfgs.coach.kind,
        "coach_config": cfgs.coach.describe(),
        "force_limit_n": protocol.force_limit_n,
        "violation_rule": f"{protocol.consecutive_violations} consecutive samples",
        "violation_rate": protocol.violation_rate,
        "replan_steps": protocol.replan_steps,
        # every adaptor knob with its unit in its name (per-task values such as the contact stiffness
        # and reference mass are None here: the task's TaskSpec fills them in)
        "adaptor_config": adaptor,
        # the threshold alpha starts at (adaptor_config's None: min(20 N, 2/3 of the force limit))
        "alpha_soft_threshold_n": adaptor.soft_threshold_n,
        "impedance_range_n_per_m": protocol.impedance_range_n_per_m,  # None: each task's
        # every knob's effective value (defaults, --config file, flags), as `--config` reads it back
        "config": config_meta(cfgs),
        "config_file": getattr(args, "config", None),
        # what the episodes kept beyond their traces (never changes an episode)
        "tick_log": bool(getattr(args, "tick_log", False)),
        "record": list(getattr(args, "record", ())),
        "video_every_steps": getattr(args, "video_every", 1),
        "python": platform.python_version(),
        "created_unix_s": time.time(),
    }
    meta.update(extra or {})
    return meta


def _policy_description(spec: PolicySpec) -> str:
    if spec.kind == "scripted":
        return "scripted stand-in (privileged sim state, VLA action format)"
    if spec.kind == "replay":
        return f"replay of recorded chunks ({spec.replay_path})"
    if spec.kind == "module":
        return f"your policy {spec.factory} (in process)"
    return f"{spec.kind} policy server at {spec.host}:{spec.resolved_port} (metadata per episode)"


def _open_journal(args: argparse.Namespace, out: Path, run_meta: dict) -> EpisodeJournal:
    """``out/episodes.jsonl``: continued with ``--resume`` (same knobs, or a one-line error), else
    started anew (an earlier run's file is replaced, as its results.json is)."""
    from compliantvla.evaluation.journal import JOURNAL_FILE, EpisodeJournal

    config = config_meta(_configs(args))
    meta = _meta(args, run_meta)
    path = out / JOURNAL_FILE
    if not getattr(args, "resume", False):
        return EpisodeJournal.start(path, config, meta)
    for tmp in out.glob("**/traces/.*.tmp"):  # traces a kill cut short (never renamed into place)
        tmp.unlink(missing_ok=True)
    for tmp in out.glob("**/videos/.*.tmp.mp4"):  # videos likewise
        tmp.unlink(missing_ok=True)
    for tmp in out.glob("**/rerun/.*.tmp.rrd"):  # and rerun recordings
        tmp.unlink(missing_ok=True)
    for tmp in out.glob("**/lerobot_episodes/.*.tmp"):  # and LeRobot episode bundles
        tmp.unlink(missing_ok=True)
    return EpisodeJournal.resume(
        path, config, meta, warn=lambda text: print(f"compliantvla {args.cmd}: {text}", file=sys.stderr)
    )


def cmd_eval(args: argparse.Namespace) -> int:
    from compliantvla.evaluation import plots, report
    from compliantvla.evaluation.html_report import write_report
    from compliantvla.evaluation.journal import sort_records
    from compliantvla.evaluation.metrics import paired_differences, summarize
    from compliantvla.evaluation.progress import ProgressLine
    from compliantvla.evaluation.runner import EvalConfig, episode_keys, run_eval, validate_tasks
    from compliantvla.formats import check_choice

    tasks = _tasks(args.tasks)
    if not tasks:
        raise UserError(f"--tasks names no task; expected some of {', '.join(TASK_IDS)}")
    validate_tasks(tasks)  # a ValueError: one line, exit 2
    stages = _tasks(args.stages)
    if not stages:
        raise UserError(f"--stages names no stage; expected some of {', '.join(STAGES)}")
    for stage in stages:
        check_choice("--stages entry", stage, STAGES)
    cfgs = _configs(args)
    if args.ray_address is not None:
        from compliantvla.evaluation.ray_pool import RayUnavailableError, probe_address, require_ray

        try:
            require_ray(args.ray_address)
        except RayUnavailableError as err:
            raise UserError(str(err), code=1) from None
        probe_address(args.ray_address)  # nothing listening: one line now, not after minutes of retries
    # on Ray, --workers is the number of actors; not given: one per CPU of the cluster (0)
    ray_default = args.ray_address is not None and "workers" not in getattr(args, "given", set())
    _check_recording(args)
    cfg = EvalConfig(
        tasks=tasks,
        episodes=args.episodes,
        seed=args.seed,
        stages=stages,
        severity=args.severity[0],
        coach=cfgs.coach,
        workers=0 if ray_default else args.workers,
        protocol=cfgs.protocol,
        policy=cfgs.policy,
        tick_log=args.tick_log,
        record=args.record,
        video_every_steps=args.video_every,
        viewer_url=_viewer_url(args),
        ray_address=args.ray_address,
    )
    if Stage.ADAPTOR in stages and cfgs.coach.kind in ("openai", "replay"):
        from compliantvla.evaluation.runner import make_coach

        make_coach(cfg.coach, tasks[0], cfg.seeds[0])  # fail now on a missing key or recording
    out = _out_dir(args.out)
    severities = args.severity
    total = len(severities) * len(tasks) * len(stages) * args.episodes
    t0 = time.perf_counter()
    run_meta = {"tasks": list(tasks), "episodes": args.episodes, "seed": args.seed}
    if args.ray_address is not None:
        run_meta["ray_address"] = args.ray_address
    journal = _open_journal(args, out, run_meta)
    keys = {k for sev in severities for k in episode_keys(dataclasses.replace(cfg, severity=sev))}
    resumed = len(keys & journal.done)
    progress = ProgressLine(total=total, resumed=resumed)
    progress.start()
    try:
        for sev in severities:
            # One severity: traces in out/traces; a sweep: out/severity_<s>/traces per severity.
            sub = out if len(severities) == 1 else out / f"severity_{sev:g}"
            run_eval(dataclasses.replace(cfg, severity=sev), sub, progress.update, journal=journal)
    finally:
        progress.close()
        journal.close()
    wall = time.perf_counter() - t0
    # results.json is derived from the journal: this run's episodes and those it resumed
    records = sort_records(journal.records, tasks, severities)
    if "lerobot" in args.record:  # built from every episode's bundle, resumed ones too (cli_record.py)
        from compliantvla.cli_record import describe, write_eval_datasets

        for dataset in write_eval_datasets(out, records, severities):
            print(f"lerobot: {describe(dataset)}")
    result = report.write_results(
        out, records, _meta(args, {**run_meta, "wall_s": wall, "resumed_episodes": resumed})
    )
    summary = summarize(records)
    report.print_table(summary, paired_differences(records))
    if not args.no_plots:
        plot_dir = out / "plots"
        for sev in severities:
            sub = out if len(severities) == 1 else out / f"severity_{sev:g}"
            suffix = "" if len(severities) == 1 else f"_severity_{sev:g}"
            for task in tasks:
                traces = _stage_traces(sub / "traces", task, args.seed, stages)
                if traces:  # none when every stage's episode ended in error before its first step
                    plots.plot_task_comparison(
                        task,
                        traces,
                        plot_dir / f"{task}_force_stiffness{suffix}.png",
                        force_limit_n=cfgs.protocol.force_limit_n,
                    )
        plots.plot_outcomes(summary, plot_dir / "outcomes.png")
        if len(severities) > 1:
            sev_of = {r["policy"]: float(r["severity"]) for r in records if r.get("severity") is not None}
            plots.plot_robustness(summary, sev_of, plot_dir / "robustness.png")
        print(f"plots: {plot_dir}")
        files = write_report(out)
        print(f"report: {files.html} ({files.markdown.name} beside it)")
    print(f"results: {out / report.RESULTS_JSON} ({len(result['episodes'])} episodes, {wall:.0f} s)")
    return _explain_failures(args, records)


def _explain_failures(args: argparse.Namespace, records: list[dict]) -> int:
    """Print each distinct reason an episode ended in ``error`` once (task, stage, seed, reason);
    1 when any episode ended in error or the coach never answered a request, else 0."""
    errors = [r for r in records if r["outcome"] == "error"]
    counts = Counter(r["reason"] for r in errors)
    seen: set[str] = set()
    for rec in errors:
        if rec["reason"] not in seen:
            seen.add(rec["reason"])
            n = counts[rec["reason"]]
            also = f" (and {n - 1} more episode{'s' if n > 2 else ''})" if n > 1 else ""
            print(
                f"compliantvla {args.cmd}: error in {rec['task']} {rec['stage']} seed {rec['seed']}{also}: "
                f"{_one_line(rec['reason'])}",
                file=sys.stderr,
            )
    if records and len(errors) == len(records):
        print(f"compliantvla {args.cmd}: every episode ended in error", file=sys.stderr)
        return 1
    code = 0
    if errors:
        n_err, n = len(errors), len(records)
        print(f"compliantvla {args.cmd}: {n_err} of {n} episodes ended in error", file=sys.stderr)
        code = 1
    stats = [r["coach_stats"] for r in records if r.get("coach_stats") and r["outcome"] != "error"]
    requests = sum(st.get("requests", 0) for st in stats)
    if requests and not sum(st.get("replies", 0) for st in stats):
        failures: dict[str, int] = {}
        for st in stats:
            for kind, n in (st.get("failures") or {}).items():
                failures[kind] = failures.get(kind, 0) + n
        why = ", ".join(f"{k} {n}" for k, n in sorted(failures.items())) or "none counted"
        where = ""
        coach = _configs(args).coach
        if coach.kind == "openai":
            where = f" (--coach-base-url {coach.base_url or 'https://api.openai.com/v1'})"
        print(
            f"compliantvla {args.cmd}: the coach never answered: {requests} requests, 0 replies "
            f"(failures: {why}); the offline fallback gave all advice{where}",
            file=sys.stderr,
        )
        return 1
    return code


def cmd_run(args: argparse.Namespace) -> int:
    if getattr(args, "robot", "sim") == "franka":  # the real-robot path (robots/cli_franka.py)
        from compliantvla.robots.cli_franka import cmd_run_franka

        if args.tick_log or args.record:
            raise UserError("--tick-log and --record are for the simulated tasks (not --robot franka)")

        # this module's helpers, passed in: under `python -m compliantvla.cli` it is __main__
        return cmd_run_franka(args, _configs, _out_dir, UserError)
    if len(args.severity) != 1:
        raise UserError("run takes one --severity value (eval takes a list)")
    from compliantvla.evaluation import plots, report
    from compliantvla.evaluation.protocol import EpisodeRecording, run_episode
    from compliantvla.evaluation.runner import make_coach, make_env, save_tick_log, validate_tasks
    from compliantvla.policies.factory import make_policy

    tasks = _tasks(args.task)
    validate_tasks(tasks)
    if len(tasks) != 1:
        listed = ",".join(tasks) or repr(args.task)
        raise UserError(f"run takes one task, got {listed} (eval takes a list: eval --tasks {listed})")
    args.task = tasks[0]
    cfgs = _configs(args)
    protocol = cfgs.protocol
    _check_recording(args)
    out = _out_dir(args.out)
    coach = make_coach(cfgs.coach, args.task, args.seed) if args.stage == Stage.ADAPTOR else None
    render = protocol.frame_every_steps > 0 or (coach is not None and coach.needs_images)
    video = "video" in args.record  # rendering costs time: only when a video is asked for
    viewer_url = _viewer_url(args)
    rrd = "rerun" in args.record
    frames_wanted = video or rrd or viewer_url is not None or "lerobot" in args.record
    env = make_env(args.task, render=render or cfgs.policy.needs_images or frames_wanted)
    recording = EpisodeRecording(tick_log=args.tick_log, video_every_steps=args.video_every)
    sinks: list = []
    try:
        if video:
            from compliantvla.evaluation.video import EpisodeVideo

            sinks.append(
                EpisodeVideo(
                    out / "episode.mp4",
                    fps=env.task.control_hz / args.video_every,  # video time = episode time
                    force_limit_n=protocol.force_limit_n,
                    title=f"{args.task} {args.stage} seed {args.seed}",
                )
            )
        if rrd or viewer_url is not None:
            from compliantvla.evaluation.rerun_log import EpisodeRerun

            sinks.append(
                EpisodeRerun(
                    out / "episode.rrd" if rrd else None,
                    viewer_url=viewer_url,
                    name=f"{args.task} {args.stage} seed {args.seed}",
                    force_limit_n=protocol.force_limit_n,
                )
            )
        from compliantvla.evaluation.frame_sinks import fan_out

        recording.video = fan_out(sinks)
        lerobot = None
        if "lerobot" in args.record:  # every step's images for the dataset (evaluation/lerobot_dataset.py)
            from compliantvla.evaluation.lerobot_dataset import LeRobotFrames

            lerobot = recording.video = LeRobotFrames(recording.video, args.video_every)
            recording.video_every_steps = 1
        policy = make_policy(cfgs.policy, args.task, args.severity[0], env)
        record, trace, frames = run_episode(env, policy, args.stage, args.seed, coach, protocol, recording)
        ticks_per_step = env.task.ticks_per_step
    except BaseException:
        for sink in sinks:
            sink.abort()
        raise
    finally:
        env.close()
    for sink in sinks:
        if hasattr(sink, "finish"):
            sink.finish(trace)  # rerun: the steps no frame came for, from the trace
        else:
            sink.close()
    if args.tick_log:
        save_tick_log(out / "ticks.npz", recording.ticks, ticks_per_step)
    record["severity"] = args.severity[0]
    if lerobot is not None:
        from compliantvla.cli_record import describe, write_run_dataset

        print(f"lerobot: {describe(write_run_dataset(out, lerobot, trace, record, env))}")
    np.savez_compressed(
        out / "trace.npz", **{k: np.asarray(v, dtype=str if k == "phase" else None) for k, v in trace.items()}
    )
    if frames["time_s"]:
        np.savez_compressed(
            out / "frames.npz",
            time_s=np.array(frames["time_s"]),
            wrist=np.stack(frames["wrist"]),
            overview=np.stack(frames["overview"]),
        )
    (out / "episode.json").write_text(
        json.dumps(report.to_jsonable({"meta": _meta(args), "episode": record}), indent=2)
    )
    if record["steps"]:
        plots.plot_trace(
            trace,
            out / "force_stiffness.png",
            f"{args.task} {args.stage} seed {args.seed}: {record['outcome']}",
            force_limit_n=protocol.force_limit_n,
        )
    print(
        f"{args.task} {args.stage} seed {args.seed}: {record['outcome']} {record['reason']} "
        f"steps {record['steps']}; {_verdicts(record, protocol.force_limit_n)} -> {out}"
    )
    return _explain_failures(args, [record])


def _verdicts(record: dict, limit_n: float) -> str:
    """Both force verdicts of one episode (3 consecutive samples over the limit): at the env rate
    and at the physics rate (1 kHz on the MuJoCo tasks); ``--violation-rate`` picks the decisive one."""

    def one(rate: str, peak: list, samples: int, tripped: bool) -> str:
        top = max(peak) if peak else float("nan")
        word = "VIOLATION" if tripped else "ok"
        decisive = "*" if record.get("violation_rate") == rate else ""
        return f"{rate}{decisive} {word} (peak |F| {top:.1f} N, {samples} samples over)"

    env = one("env", record["peak_force_n"], record["violation_samples"], record["force_violation_env"])
    phys = one(
        "physics",
        record["peak_force_physics_n"],
        record["violation_samples_physics"],
        record["force_violation_physics"],
    )
    return f"force verdicts at {limit_n:g} N: {env}, {phys}"


def cmd_serve(args: argparse.Namespace) -> int:
    from compliantvla.policies.server import PolicyServer, load_policy_spec

    key = os.environ.get(args.api_key_env) if args.api_key_env else None
    if args.api_key_env and not key:
        raise UserError(f"environment variable {args.api_key_env} (--api-key-env) is not set")
    policy = load_policy_spec(args.policy)
    server = PolicyServer(policy, host=args.host, port=args.port, api_key=key)
    print(f"serving {args.policy} on ws://{args.host}:{args.port} (Ctrl-C to stop)")
    with contextlib.suppress(KeyboardInterrupt):
        server.serve_forever()
    return 0


def _floats(text: str | None, n: tuple[int, ...], flag: str) -> np.ndarray | None:
    if text is None:
        return None
    try:
        vals = np.array([float(v) for v in text.split(",")])
    except ValueError:
        vals = np.array([])
    if vals.size not in n or not np.all(np.isfinite(vals)):
        raise UserError(f"{flag} expects {' or '.join(map(str, n))} comma-separated numbers, got {text!r}")
    return vals


def _coach_images(args: argparse.Namespace) -> dict[str, np.ndarray]:
    """The camera images for ``coach``: one frame of a ``run``'s frames.npz, and/or PNG/JPEG files."""
    images: dict[str, np.ndarray] = {}
    if args.frames:
        path = Path(args.frames)
        if path.is_dir():
            path = path / "frames.npz"
        if not path.is_file():
            raise UserError(
                f"--frames {args.frames}: no such file (a `compliantvla run` folder's frames.npz)"
            )
        from compliantvla.evaluation.report import read_npz

        data = read_npz(path, "--frames")  # a truncated file: one line naming it, not BadZipFile
        if not {"wrist", "overview"} <= set(data):
            raise UserError(f"--frames {path}: not a frames.npz (needs 'wrist' and 'overview')")
        n = len(data["wrist"])
        if not -n <= args.frame_index < n:
            raise UserError(f"--frame-index {args.frame_index}: {path} holds {n} frames")
        images = {key: np.asarray(data[key][args.frame_index]) for key in ("wrist", "overview")}
    for key in ("wrist", "overview"):
        path = getattr(args, key)
        if path:
            from PIL import Image, UnidentifiedImageError

            try:
                images[key] = np.asarray(Image.open(path).convert("RGB"))
            except UnidentifiedImageError:
                raise UserError(f"--{key} {path}: not an image file") from None
    return images


def cmd_coach(args: argparse.Namespace) -> int:
    from compliantvla.coach.base import CoachInput
    from compliantvla.formats import ImpedanceRange

    force = _floats(args.force, (3, 6), "--force")
    assert force is not None  # --force is required
    wrench = np.zeros(6)
    wrench[: force.size] = force
    vel = _floats(args.velocity, (3,), "--velocity")
    motion = _floats(args.motion, (3,), "--motion")
    if not 0 < args.k_min <= args.k_max:
        raise UserError(f"need 0 < --k-min <= --k-max, got {args.k_min:g} and {args.k_max:g}")
    images = _coach_images(args)
    if args.backend == "openai" and set(images) != {"wrist", "overview"}:
        raise UserError(
            "the openai coach needs both camera images: --frames DIR/frames.npz (what `compliantvla run` "
            "saves) or --wrist PNG --overview PNG"
        )
    inp = CoachInput(
        time_s=0.0,
        instruction=args.instruction,
        wrench_base_n=wrench,
        ee_velocity_m_per_s=vel if vel is not None else np.zeros(3),
        gripper_closed=args.gripper_closed,
        commanded_motion_m=motion if motion is not None else np.zeros(3),
        impedance_range=ImpedanceRange(args.k_min, args.k_max),
        images=images,
    )
    from compliantvla.coach.factory import CoachSpec, build_coach

    coach = build_coach(
        CoachSpec(
            kind=args.backend,
            base_url=args.base_url,
            model=args.model,
            api_key_env=args.api_key_env,
            mode=args.mode,
            timeout_s=args.timeout,
        )
    )
    if hasattr(coach, "reset"):
        coach.reset()
    t0 = time.perf_counter()
    try:
        advice = coach.advise(inp)
    except Exception as err:
        if type(err).__name__ != "CoachReplyError":
            raise
        url = args.base_url or "https://api.openai.com/v1"
        raise UserError(f"{err} (--base-url {url})", code=1) from err
    latency = time.perf_counter() - t0
    out = {
        "phase": advice.phase.value,
        "stiffness_n_per_m": advice.stiffness_n_per_m.tolist(),
        "damping_ns_per_m": advice.damping_ns_per_m.tolist(),
        "reason": advice.reason,
        "latency_s": latency,
    }
    if args.json:
        print(json.dumps(out))
    else:
        k, d = out["stiffness_n_per_m"], out["damping_ns_per_m"]
        print(
            f"phase {out['phase']}\nK [N/m]   {k[0]:.0f} {k[1]:.0f} {k[2]:.0f}\n"
            f"D [N s/m] {d[0]:.0f} {d[1]:.0f} {d[2]:.0f}\n"
            f"reason    {out['reason']}\nlatency   {latency:.3f} s"
        )
    return 0


def _stage_traces(folder: Path, task: str, seed: int, stages) -> dict:
    """The traces of one task and seed that hold at least one step, by stage."""
    from compliantvla.evaluation.plots import load_trace  # a bad file: one line naming it

    traces = {}
    for stage in stages:
        path = folder / f"{task}_{stage}_{seed}.npz"
        if path.exists():
            trace = load_trace(path)
            if len(trace["time_s"]):
                traces[stage] = trace
    return traces


def cmd_plot(args: argparse.Namespace) -> int:
    from compliantvla.evaluation import plots, report
    from compliantvla.evaluation.plots import load_trace  # a bad file: one line naming it

    src = Path(args.results)
    if not src.is_dir():
        what = "is a file, not a folder" if src.exists() else "no such folder"
        raise UserError(f"{args.results}: {what} (an `eval --out` or `run --out` folder)")
    if not (src / "trace.npz").exists() and not (src / report.RESULTS_JSON).exists():
        raise UserError(f"{args.results}: holds neither {report.RESULTS_JSON} (eval) nor trace.npz (run)")
    if (src / "trace.npz").exists():
        trace = load_trace(src / "trace.npz")
        if not len(trace["time_s"]):
            raise UserError(f"{args.results}: the episode ended before its first step (see episode.json)")
        plots.plot_trace(trace, src / "force_stiffness.png", src.name)
        print(src / "force_stiffness.png")
        return 0
    res = report.load_results(src)
    plots.plot_outcomes(res["summary"], src / "plots" / "outcomes.png")
    for task in dict.fromkeys(r["task"] for r in res["episodes"]):
        seed = min(r["seed"] for r in res["episodes"] if r["task"] == task)
        traces = _stage_traces(src / "traces", task, seed, STAGES)
        if traces:
            plots.plot_task_comparison(
                task,
                traces,
                src / "plots" / f"{task}_force_stiffness.png",
                force_limit_n=res["meta"].get("force_limit_n", 30.0),
            )
    print(src / "plots")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from compliantvla.evaluation.html_report import EpisodeChoiceError, parse_episode_choices, write_report

    try:
        episodes = None if args.episodes is None else parse_episode_choices(args.episodes)
    except EpisodeChoiceError as err:
        raise UserError(f"--episodes {err}") from None
    src = Path(args.results)
    if not src.is_dir():
        what = "is a file, not a folder" if src.exists() else "no such folder"
        raise UserError(f"{args.results}: {what} (an `eval --out` folder)")
    if not (src / "results.json").exists() and not (src / "episodes.jsonl").exists():
        raise UserError(
            f"{args.results}: holds neither results.json nor episodes.jsonl (an `eval --out` folder)"
        )
    try:
        files = write_report(
            src,
            warn=lambda text: print(f"compliantvla {args.cmd}: {text}", file=sys.stderr),
            episodes=episodes,
        )
    except EpisodeChoiceError as err:
        raise UserError(f"--episodes {err}") from None
    print(files.markdown)
    print(files.html)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Measure the 1 kHz path against its baselines (bench.py); ``--json``: the figures as JSON."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from compliantvla.bench import FIGURE_NAMES, format_table, run_bench

    only = None
    if args.only:
        only = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = sorted(set(only) - set(FIGURE_NAMES))
        if unknown:
            raise UserError(f"--only {','.join(unknown)}: unknown; expected any of {', '.join(FIGURE_NAMES)}")
    log = None if args.json else (lambda line: print(line, file=sys.stderr, flush=True))
    # the backends print as they load (LIBERO's task order): stdout holds the figures alone
    with contextlib.redirect_stdout(sys.stderr):
        figs, info = run_bench(only=only, ticks=args.ticks, quick=args.quick, log=log)
    if args.json:
        print(json.dumps([f.as_json() for f in figs], indent=1))
    else:
        print(format_table(figs))
        for line in info:
            print(line)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="compliantvla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--version", action="version", version=__version__)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug",
        action="store_true",
        help="show the traceback of an error (also COMPLIANTVLA_DEBUG=1)",
    )
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    p = sub.add_parser(
        "eval",
        help="two-stage evaluation: baseline controller vs. adaptor, paired seeds",
        parents=[common],
        formatter_class=_HelpFormatter,
        description=_KNOBS_HELP,
        usage=_KNOBS_USAGE,
    )
    p.add_argument(
        "--tasks", "--task", dest="tasks", default="R1,R2", help=f"comma-separated task ids: {_TASK_LIST}"
    )
    p.add_argument("--episodes", type=_positive_int, default=10, help="seeds per task and stage (>= 1)")
    p.add_argument("--seed", type=int, default=0, help="first seed; episodes use seed .. seed+N-1")
    p.add_argument("--stages", default="baseline,adaptor", help=f"comma-separated: {', '.join(STAGES)}")
    p.add_argument("--out", default="runs/eval", help="output folder (results.json, traces, plots)")
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes (with --ray-address: Ray actors; not given there: one per CPU of the cluster)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="run the episodes on a Ray cluster: auto (the one `ray start --head` started here), "
        "HOST:PORT or ray://HOST:PORT; results stream into the same episodes.jsonl (needs the ray extra)",
    )
    p.add_argument("--no-plots", action="store_true", help="no figures and no report (results files only)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out: episodes its episodes.jsonl holds are not run again (the "
        "knobs must be the same; tasks, episodes and severities may grow)",
    )
    _add_protocol_args(p)
    p.set_defaults(func=cmd_eval, subparser=p)

    p = sub.add_parser(
        "run",
        help="one episode with its time series, plot and camera frames",
        parents=[common],
        formatter_class=_HelpFormatter,
        description=_KNOBS_HELP,
        usage=_KNOBS_USAGE,
    )
    p.add_argument(
        "--task",
        "--tasks",
        dest="task",
        required=True,
        help=f"one task id: {_TASK_LIST} (a list is an error: eval runs several)",
    )
    p.add_argument("--stage", default=Stage.ADAPTOR.value, choices=list(STAGES), help="the stage to run")
    p.add_argument("--seed", type=int, default=0, help="the episode's seed")
    p.add_argument("--out", default="runs/episode", help="output folder (episode.json, trace.npz, frames)")
    p.add_argument(
        "--frames-every",
        type=_nonnegative_int,
        default=10,
        help="save camera frames every k env steps (0: none)",
    )
    _add_protocol_args(p)
    add_robot_run_args(p)
    p.set_defaults(func=cmd_run, subparser=p)

    p = sub.add_parser("serve", help="serve a policy over the openpi websocket protocol", parents=[common])
    # --policy-host/-port/-api-key-env: the names eval and run give the client side of the same server
    p.add_argument("--policy", required=True, help="replay:PATH or MODULE:FACTORY")
    p.add_argument("--host", "--policy-host", dest="host", default="127.0.0.1")
    p.add_argument("--port", "--policy-port", dest="port", type=int, default=8000)
    p.add_argument(
        "--api-key-env",
        "--policy-api-key-env",
        dest="api_key_env",
        default=None,
        help="environment variable holding the API key to require",
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("coach", help="ask a coach once about one observation", parents=[common])
    # each flag also under the name eval and run give it (--coach, --coach-base-url, ...)
    p.add_argument(
        "--backend",
        "--coach",
        dest="backend",
        default="offline",
        choices=["offline", "rules", "scenario", "openai"],
    )
    p.add_argument(
        "--base-url",
        "--coach-base-url",
        dest="base_url",
        default=None,
        help="openai: server URL (default api.openai.com)",
    )
    p.add_argument("--model", "--coach-model", dest="model", default="gpt-4o-mini")
    p.add_argument(
        "--api-key-env",
        "--coach-api-key-env",
        dest="api_key_env",
        default=None,
        metavar="VAR",
        help="openai: variable holding the key, sent to --base-url (default: OPENAI_API_KEY, "
        "sent to api.openai.com only)",
    )
    p.add_argument(
        "--mode",
        "--coach-mode",
        dest="mode",
        default="two_step",
        choices=["two_step", "combined"],
        help="openai: prompts",
    )
    p.add_argument("--instruction", required=True)
    p.add_argument(
        "--frames",
        default=None,
        metavar="FRAMES.npz",
        help="camera images from a `run` (its folder or frames.npz; the openai backend needs images)",
    )
    p.add_argument(
        "--frame-index", type=int, default=-1, help="which saved frame --frames takes (default: the last)"
    )
    p.add_argument("--wrist", default=None, help="wrist camera image file (PNG/JPEG; overrides --frames)")
    p.add_argument("--overview", default=None, help="overview camera image file (overrides --frames)")
    p.add_argument(
        "--timeout",
        "--coach-timeout",
        dest="timeout",
        type=float,
        default=None,
        help="openai: seconds for the whole request (default 10)",
    )
    p.add_argument("--force", required=True, help="FX,FY,FZ[,TX,TY,TZ] in N (and Nm)")
    p.add_argument("--velocity", default=None, help="VX,VY,VZ in m/s")
    p.add_argument("--motion", default=None, help="commanded motion over one env step DX,DY,DZ in m")
    p.add_argument("--gripper-closed", action="store_true")
    p.add_argument("--k-min", type=float, default=300.0)
    p.add_argument("--k-max", type=float, default=1500.0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_coach)

    p = sub.add_parser(
        "plot", help="redraw plots from a results folder or an episode folder", parents=[common]
    )
    p.add_argument("results")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser(
        "report",
        help="write report.md and a self-contained report.html for an eval folder",
        parents=[common],
    )
    p.add_argument(
        "results", help="an `eval --out` folder (results.json, or the episodes.jsonl of a run cut short)"
    )
    p.add_argument(
        "--episodes",
        default=None,
        metavar="TASK:STAGE:SEED[:SEVERITY],...",
        help="draw the force/stiffness profiles of these episodes only (e.g. R2:adaptor:0,R2:baseline:0; "
        "without SEVERITY, at every severity of a sweep); default: each task's first seed, both stages",
    )
    p.set_defaults(func=cmd_report)

    add_robot_sim_parser(sub, common)
    add_record_parser(sub, common)  # `record`: LeRobot demonstrations (cli_record.py)

    p = sub.add_parser(
        "bench",
        help="the 1 kHz path's cost: each figure against its baseline, measured in one run (bench.py)",
        parents=[common],
    )
    p.add_argument("--ticks", type=_positive_int, default=5000, help="R2 ticks for the tick figures")
    p.add_argument("--json", action="store_true", help="print the figures as a JSON list")
    p.add_argument("--only", default=None, help="comma-separated figure names (default: all)")
    p.add_argument("--quick", action="store_true", help="fewer samples: a smoke run, not figures to publish")
    p.set_defaults(func=cmd_bench)
    return ap


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """``argv`` parsed; for eval and run also ``given``: the dests given on the command line (so a
    flag given at its default still overrides ``--config``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    subparser = getattr(args, "subparser", None)
    if subparser is not None:
        args.given = explicit_dests(subparser, argv[argv.index(args.cmd) + 1 :])
    return args


def configs_from_argv(argv: list[str]) -> Configs:
    """The configs an ``eval``/``run`` command line would run with, without running anything."""
    return _configs(parse_args(argv))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"compliantvla {args.cmd}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        found = _user_error(err)
        if found is None or args.debug or os.environ.get("COMPLIANTVLA_DEBUG", "") not in ("", "0"):
            raise
        code, message = found
        print(f"compliantvla {args.cmd}: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
