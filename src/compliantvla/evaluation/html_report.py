"""The report a person reads: ``DIR/report.md`` and a self-contained ``DIR/report.html``.

Built from the results folder only (``results.json``, or the journal ``episodes.jsonl`` when the
run never got to write results: a crashed run is readable too; traces for the profiles):

- the run: policy, coach, severities, force rule, episodes;
- success per task, baseline vs adaptor (bar chart with Wilson 95% intervals, and the table);
- how the episodes ended, with both force verdicts: the env-rate one (``force_violation_env``, the
  decisive one unless ``violation_rate`` says physics) and the 1 kHz one (``force_violation_physics``);
- the paired differences on the same seeds: both success rates with Wilson intervals, the
  difference, the discordant pairs and McNemar's exact p;
- the adaptor's applied stiffness per coach phase, where the records have it;
- the paper's own numbers beside ours, as a reference (``data/paper_results.json``, read from the
  paper's .tex: its ``source`` names the table and sections);
- force/stiffness profiles with the coach's phases shaded (from traces): each task's first seed in
  both stages, or the episodes chosen with ``episodes=`` (``compliantvla report DIR --episodes
  TASK:STAGE:SEED[:SEVERITY],...``);
- the robustness curve over the stand-in's severity when the run swept it.

Figures are PNGs in ``DIR/report/`` (linked from the Markdown) and inlined as base64 data URLs in
the HTML, so the HTML file alone is the whole report (mail it, attach it to an issue). A small
script in the page sets ``document.title`` to ``report ready: N/N images`` once every image has
decoded (``report broken: ...`` otherwise), which the headless-browser test reads.
"""

from __future__ import annotations

import base64
import html
import importlib.resources
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from compliantvla.evaluation import plots
from compliantvla.evaluation.journal import JOURNAL_FILE, read_journal, sort_records
from compliantvla.evaluation.metrics import wilson_interval
from compliantvla.evaluation.report import RESULTS_JSON, _atomic_write, load_results, write_results
from compliantvla.formats import OUTCOMES, STAGES, Stage

REPORT_MD = "report.md"
REPORT_HTML = "report.html"
FIGURE_DIR = "report"
PAPER_RESULTS = "paper_results.json"  # in compliantvla/evaluation/data/ (package data)
PAPER_SECTION = "The paper's numbers (reference)"


@dataclass
class Table:
    """A table: header cells and rows of text cells (already formatted, units in the header)."""

    header: list[str]
    rows: list[list[str]]


@dataclass
class FigureRef:
    """A figure file and its caption."""

    path: Path
    caption: str


@dataclass
class Section:
    """A titled part of the report: paragraphs (str), tables and figures, in order."""

    title: str
    blocks: list[str | Table | FigureRef] = field(default_factory=list)


@dataclass(frozen=True)
class EpisodeChoice:
    """One episode whose profile the report draws: ``TASK:STAGE:SEED[:SEVERITY]``.

    ``severity`` None: the episode at every severity of the run (a run of one severity has one).
    """

    task: str
    stage: str
    seed: int
    severity: float | None = None

    def label(self) -> str:
        """The choice as it is written on the command line."""
        tail = "" if self.severity is None else f":{self.severity:g}"
        return f"{self.task}:{self.stage}:{self.seed}{tail}"


class EpisodeChoiceError(ValueError):
    """A chosen episode that is malformed or not in the run (one line; the CLI names ``--episodes``)."""


@dataclass(frozen=True)
class _ChosenTrace:
    """A chosen episode resolved against the run: its severity, outcome and trace file."""

    choice: EpisodeChoice
    severity: float | None
    outcome: str
    path: Path


@dataclass
class ReportFiles:
    """What ``write_report`` wrote."""

    markdown: Path
    html: Path
    figures: list[Path]


# ---------------------------------------------------------------------------------------------- data


def load_run(results_dir: str | os.PathLike[str], warn: Any = None) -> dict:
    """The results document of a run folder.

    ``results.json`` when it holds every episode the journal does; otherwise (the run crashed or
    is still going) ``results.json`` is derived again from ``episodes.jsonl`` first, with the meta
    the journal's header recorded. ``warn(message)`` hears about a torn last journal line.
    """
    folder = Path(results_dir)
    journal_path = folder / JOURNAL_FILE
    results_path = folder / RESULTS_JSON
    if not journal_path.exists():
        return load_results(folder)
    contents = read_journal(journal_path)
    if contents.torn is not None and warn is not None:
        warn(contents.torn.message(journal_path))
    records = contents.records
    if results_path.exists():
        doc = load_results(folder)
        if len(doc["episodes"]) >= len(records):
            return doc
    if not records:
        raise ValueError(f"{journal_path}: no finished episode yet, nothing to report")
    meta = dict((contents.header or {}).get("meta") or {})
    meta["derived_from"] = JOURNAL_FILE
    tasks = meta.get("tasks") or ()
    sev = meta.get("severity")
    sevs = sev if isinstance(sev, list) else [sev] if sev is not None else []
    return write_results(folder, sort_records(records, tasks, sevs), meta)


def load_paper_results() -> dict:
    """What the paper reports, as read from its .tex (``evaluation/data/paper_results.json``).

    Keys: ``source`` (where in the .tex), ``per_task_numbers`` (why there are none per task),
    ``force_rule``, ``simulation`` (averages, maxima and the tasks T1-T8 with their VLAs),
    ``real_world`` (R1, R2: the adaptor's stiffness ranges) and ``unmapped`` (our task ids left out,
    with the reason).
    """
    resource = importlib.resources.files("compliantvla.evaluation") / "data" / PAPER_RESULTS
    return json.loads(resource.read_text(encoding="utf-8"))


def parse_episode_choices(text: str) -> list[EpisodeChoice]:
    """``"R2:adaptor:0,R2:baseline:0:0.5"`` -> the choices, in order, without repeats.

    Raises EpisodeChoiceError (one line) for an empty list or a malformed item; whether the episodes
    are in a run is checked against the run (``write_report``).
    """
    choices: list[EpisodeChoice] = []
    for item in (part.strip() for part in text.split(",")):
        parts = item.split(":")
        if len(parts) not in (3, 4) or not all(parts):
            raise EpisodeChoiceError(f"{item!r}: expected TASK:STAGE:SEED or TASK:STAGE:SEED:SEVERITY")
        task, stage, seed_text = parts[:3]
        if stage not in STAGES:
            raise EpisodeChoiceError(f"{item!r}: stage must be one of {', '.join(STAGES)}, got {stage!r}")
        try:
            seed = int(seed_text)
        except ValueError:
            raise EpisodeChoiceError(f"{item!r}: seed must be an integer, got {seed_text!r}") from None
        severity = None
        if len(parts) == 4:
            try:
                severity = float(parts[3])
            except ValueError:
                raise EpisodeChoiceError(f"{item!r}: severity must be a number, got {parts[3]!r}") from None
            if not math.isfinite(severity):
                raise EpisodeChoiceError(f"{item!r}: severity must be finite")
        choices.append(EpisodeChoice(task, stage, seed, severity))
    return list(dict.fromkeys(choices))


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.0f}%"


def _ci(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"[{100 * lo:.0f}-{100 * hi:.0f}%]"


def _num(x: Any, fmt: str = "{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def _severities(records: Sequence[Mapping[str, Any]]) -> list[float]:
    return sorted({float(r["severity"]) for r in records if r.get("severity") is not None})


def _count(records: Sequence[Mapping[str, Any]], key: str) -> str:
    """How many records have ``key`` true, or ``-`` when none records it (older results)."""
    known = [r[key] for r in records if r.get(key) is not None]
    return f"{sum(bool(v) for v in known)}" if known else "-"


def _groups(records: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str, str], list[Mapping[str, Any]]]:
    out: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        out.setdefault((r["task"], r["policy"], r["stage"]), []).append(r)
    return out


# ---------------------------------------------------------------------------------------------- sections


def _run_section(doc: Mapping[str, Any], folder: Path) -> Section:
    meta, eps = doc["meta"], doc["episodes"]
    tasks = list(dict.fromkeys(r["task"] for r in eps))
    sevs = _severities(eps)
    rate = meta.get("violation_rate", "env")
    rows = [
        ["folder", str(folder)],
        ["episodes", f"{len(eps)} ({', '.join(tasks)}; stages {', '.join(s for s in STAGES)})"],
        ["policy", str(meta.get("policy", "-"))],
        ["coach (adaptor stage)", str(meta.get("coach", "-"))],
        ["severity", ", ".join(f"{s:g}" for s in sevs) or "-"],
        [
            "force rule",
            f"|F| > {meta.get('force_limit_n', 30.0):g} N on any axis for "
            f"{meta.get('violation_rule', '3 consecutive samples')}, decisive at the {rate} rate",
        ],
        ["command", str(meta.get("command", "-"))],
        ["compliantvla", str(meta.get("compliantvla_version", "-"))],
    ]
    if meta.get("resumed_episodes"):
        rows.append(["resumed", f"{meta['resumed_episodes']} episodes came from an earlier, interrupted run"])
    if meta.get("derived_from"):
        rows.append(["note", f"derived from {meta['derived_from']}: the run did not finish"])
    created = meta.get("created_unix_s")
    if isinstance(created, int | float):
        rows.append(["written", time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(created))])
    return Section("The run", [Table(["", ""], rows)])


def _success_section(doc: Mapping[str, Any], fig_dir: Path) -> Section:
    summary = doc["summary"]
    fig = plots.plot_success_by_task(summary, fig_dir / "success_by_task.png")
    rows = [
        [
            r["task"],
            r["policy"],
            r["stage"],
            f"{r['successes']}/{r['episodes']} {_pct(r['success_rate'])} "
            f"{_ci(r['successes'], r['episodes'])}",
            _num(r.get("median_peak_force_n")),
            _num(r.get("median_time_to_success_s")),
        ]
        for r in summary
    ]
    table = Table(
        [
            "task",
            "policy",
            "stage",
            "success [95% Wilson]",
            "median peak |F| [N]",
            "median time to success [s]",
        ],
        rows,
    )
    return Section(
        "Success per task",
        [
            FigureRef(fig, "Success rate per task, baseline vs adaptor; error bars: Wilson 95% intervals."),
            table,
        ],
    )


def _outcome_section(doc: Mapping[str, Any], fig_dir: Path) -> Section:
    summary, eps = doc["summary"], doc["episodes"]
    groups = _groups(eps)
    limit = doc["meta"].get("force_limit_n", 30.0)
    fig = plots.plot_outcome_breakdown(summary, fig_dir / "outcomes.png")
    header = ["task", "policy", "stage", "n", *OUTCOMES, "env-rate verdict trips", "1 kHz verdict trips"]
    rows = []
    for r in summary:
        recs = groups.get((r["task"], r["policy"], r["stage"]), [])
        rows.append(
            [
                r["task"],
                r["policy"],
                r["stage"],
                str(r["episodes"]),
                *(str(r.get(f"{o}_count", 0)) for o in OUTCOMES),
                _count(recs, "force_violation_env"),
                _count(recs, "force_violation_physics"),
            ]
        )
    text = (
        f"Both force verdicts apply the same rule (any axis over {limit:g} N for 3 consecutive samples), "
        "one at the env step rate (`force_violation_env`), one at every physics tick "
        "(`force_violation_physics`; 1 kHz on our MuJoCo scenes). The decisive one ends the episode as "
        "`force_violation`; the other is recorded beside it and does not change the outcome."
    )
    return Section(
        "Outcomes and force verdicts",
        [
            text,
            FigureRef(fig, "Outcome fractions per task and stage; diamonds: 1 kHz verdict trips."),
            Table(header, rows),
        ],
    )


def _paired_section(doc: Mapping[str, Any]) -> Section:
    rows = []
    for d in doc.get("paired") or []:
        n = d["n_pairs"]
        if not n:
            rows.append([d["task"], d["policy"], "0", "-", "-", "-", "-", "-", "-", "-"])
            continue
        b = round(d["baseline_success_rate"] * n)
        a = round(d["adaptor_success_rate"] * n)
        rows.append(
            [
                d["task"],
                d["policy"],
                str(n),
                f"{b}/{n} {_ci(b, n)}",
                f"{a}/{n} {_ci(a, n)}",
                f"{100 * d['success_rate_diff']:+.0f} pp",
                f"{d['only_adaptor_succeeded']} / {d['only_baseline_succeeded']}",
                f"{d['mcnemar_p']:.3f}",
                f"{_pct(d['baseline_force_violation_rate'])} -> {_pct(d['adaptor_force_violation_rate'])}",
                f"{100 * d['force_violation_rate_diff']:+.0f} pp",
            ]
        )
    header = [
        "task",
        "policy",
        "pairs",
        "baseline success [95% Wilson]",
        "adaptor success [95% Wilson]",
        "difference",
        "only adaptor / only baseline",
        "McNemar p (exact)",
        "force violations",
        "difference",
    ]
    text = (
        "Each seed runs in both stages from the same initial state with the same policy; the difference "
        "is adaptor minus baseline over the seeds run in both. McNemar's exact test uses only the "
        "discordant pairs (one stage succeeded, the other did not)."
    )
    return Section("Paired differences (adaptor - baseline, same seeds)", [text, Table(header, rows)])


def _stiffness_section(doc: Mapping[str, Any], fig_dir: Path) -> Section | None:
    rows = []
    summary = [r for r in doc["summary"] if r["stage"] == Stage.ADAPTOR and r.get("stiffness_by_phase")]
    if not summary:
        return None
    for r in summary:
        for phase, st in r["stiffness_by_phase"].items():
            rows.append(
                [
                    r["task"],
                    r["policy"],
                    phase,
                    str(st["samples"]),
                    " / ".join(f"{v:.0f}" for v in st["mean"]),
                    " / ".join(f"{v:.0f}" for v in st["min"]),
                    " / ".join(f"{v:.0f}" for v in st["max"]),
                ]
            )
    fig = plots.plot_stiffness_by_phase(summary, fig_dir / "stiffness_by_phase.png")
    header = ["task", "policy", "phase", "env steps", "mean kx / ky / kz [N/m]", "min [N/m]", "max [N/m]"]
    return Section(
        "Stiffness per phase (adaptor)",
        [
            FigureRef(fig, "Applied stiffness per coach phase, pooled over the adaptor's episodes."),
            Table(header, rows),
        ],
    )


def _rate_pair(rows: Mapping[str, Mapping[str, Any]], key: str) -> str:
    """``baseline -> adaptor`` of one summary key (a fraction), ``-`` for a stage not run."""
    return " -> ".join(
        _pct(rows[s].get(key)) if s in rows and rows[s].get(key) is not None else "-" for s in STAGES
    )


def _stiffness_span(row: Mapping[str, Any] | None) -> str:
    """The applied stiffness of an adaptor summary row, lowest to highest over phases and axes."""
    phases = (row or {}).get("stiffness_by_phase") or {}
    lows = [v for st in phases.values() for v in st.get("min") or [] if v is not None]
    highs = [v for st in phases.values() for v in st.get("max") or [] if v is not None]
    return f"{min(lows):.0f}-{max(highs):.0f} N/m" if lows and highs else "-"


def _mean_pair(policy: str, rates: Mapping[str, Sequence[float]]) -> str:
    """``policy: 10.00% -> 20.00% (mean over N tasks)``: per-task success rates averaged per stage."""
    pair = " -> ".join(f"{100 * sum(rates[s]) / len(rates[s]):.2f}%" if rates.get(s) else "-" for s in STAGES)
    n = max(len(v) for v in rates.values())
    return f"{policy}: {pair} (mean over {n} task{'s' if n != 1 else ''})"


def _improved(
    policy: str,
    by_task_policy: Mapping[tuple[str, str], Mapping[str, Mapping[str, Any]]],
    paper_tasks: Mapping[str, Any],
) -> str:
    """``policy: k/n``: of the paper's simulation tasks in the run, where the adaptor's success was higher."""
    pairs = [
        stages
        for (task, pol), stages in by_task_policy.items()
        if pol == policy and task in paper_tasks and all(s in stages for s in STAGES)
    ]
    better = sum(s[Stage.ADAPTOR]["success_rate"] > s[Stage.BASELINE]["success_rate"] for s in pairs)
    return f"{policy}: {better}/{len(pairs)}"


def _paper_success(value: Any) -> str:
    """The paper's per-task success (null in the data: the .tex has none) as a table cell."""
    if value is None:
        return "not in the text (bar chart only)"
    return " -> ".join(_pct(value.get(s)) for s in STAGES)


def _paper_section(doc: Mapping[str, Any], paper: Mapping[str, Any] | None = None) -> Section:
    """The paper's reported numbers beside this run's, per task the paper also reports."""
    paper = paper if paper is not None else load_paper_results()
    sim, real, unmapped = paper["simulation"], paper["real_world"], paper.get("unmapped", {})
    meta = doc["meta"]
    by_task_policy: dict[tuple[str, str], dict[str, Mapping[str, Any]]] = {}
    for r in doc["summary"]:
        by_task_policy.setdefault((r["task"], r["policy"]), {})[r["stage"]] = r
    rows: list[list[str]] = []
    left_out: list[str] = []
    sim_rates: dict[str, dict[str, list[float]]] = {}
    for (task, policy), stages in by_task_policy.items():
        if task in unmapped:
            left_out.append(f"{task}: {unmapped[task]}")
            continue
        ours = [
            _rate_pair(stages, "success_rate"),
            _rate_pair(stages, "force_violation_rate"),
            _stiffness_span(stages.get(Stage.ADAPTOR)),
        ]
        if task in sim["tasks"]:
            ref = sim["tasks"][task]
            for stage, row in stages.items():
                sim_rates.setdefault(policy, {}).setdefault(stage, []).append(row["success_rate"])
            paper_cells = [
                f"{ref['paper_task']}: {ref['name']} ({ref['benchmark']}, simulation)",
                ", ".join(ref["vlas"]),
                _paper_success(ref.get("success_rate")),
                "-",
                ref.get("note") or "no per-task force figure",
            ]
        elif task in real["tasks"]:
            ref = real["tasks"][task]
            lo, hi = ref["adaptor_stiffness_range"]
            paper_cells = [
                f"real world: {ref['name']}",
                ", ".join(real["vlas"]),
                "not reported",
                f"{lo:.0f}-{hi:.0f}",
                ref.get("note") or "",
            ]
        else:
            paper_cells = ["not reported by the paper", "-", "-", "-", "-"]
        (p_task, p_vlas, p_success, p_stiff, p_note) = paper_cells
        rows.append([task, policy, p_task, p_vlas, p_success, ours[0], ours[1], p_stiff, ours[2], p_note])
    header = [
        "task (ours)",
        "policy (ours)",
        "paper's task",
        "paper's VLAs",
        "paper: success baseline -> adaptor",
        "ours: success baseline -> adaptor",
        "ours: force violations baseline -> adaptor",
        "paper: adaptor stiffness",
        "ours: adaptor stiffness (applied, min-max)",
        "the paper says",
    ]
    avg, best = sim["average_success_rate"], sim["max_success_rate"]
    suite_rows = [
        [
            "average success over the simulation tasks, baseline -> adaptor",
            f"{100 * avg['baseline']:.2f}% -> {100 * avg['adaptor']:.2f}% ({sim['average_over']})",
            "; ".join(_mean_pair(policy, by) for policy, by in sim_rates.items())
            or "- (no simulation task of the paper in this run)",
        ],
        [
            "highest success of any task (and VLA), baseline / adaptor",
            f"{_pct(best['baseline'])} / {_pct(best['adaptor'])}",
            "; ".join(
                f"{policy}: " + " / ".join(_pct(max(by[s])) if by.get(s) else "-" for s in STAGES)
                for policy, by in sim_rates.items()
            )
            or "-",
        ],
        [
            "tasks where the adaptor's success was higher",
            f"{sim['tasks_improved']} (simulation)",
            "; ".join(_improved(policy, by_task_policy, sim["tasks"]) for policy in sim_rates) or "-",
        ],
        [
            "force rule",
            f"|F| > {paper['force_rule']['limit_n']:g} N on {paper['force_rule']['axes']}, "
            f"{paper['force_rule']['consecutive_violations']} consecutive samples",
            f"|F| > {meta.get('force_limit_n', 30.0):g} N on any axis, "
            f"{meta.get('violation_rule', '3 consecutive samples')}",
        ],
    ]
    vlas_by_benchmark: dict[str, dict[str, None]] = {}
    for ref in sim["tasks"].values():
        vlas_by_benchmark.setdefault(ref["benchmark"], {}).update(dict.fromkeys(ref["vlas"]))
    sim_vlas = "; ".join(f"{', '.join(v)} on {bench}" for bench, v in vlas_by_benchmark.items())
    blocks: list[str | Table | FigureRef] = [
        f"A reference, not a replication: the paper's numbers come from real VLAs ({sim_vlas} in "
        f"simulation; {', '.join(real['vlas'])} on a real Franka Panda for the push and the wipe), on "
        f"the paper's own scenes and hardware. This run's come from {meta.get('policy', '-')} "
        f"(coach `{meta.get('coach', '-')}`) on compliantvla's scenes: a difference between the two "
        "says nothing about the paper's claim either way.",
        f"Source: {paper['source']}. Per-task numbers: {paper['per_task_numbers']}. Stiffness unit in "
        f"the paper: {real['stiffness_unit']}.",
    ]
    if rows:
        blocks.append(Table(header, rows))
    if left_out:
        blocks.append("Left out (not mapped unambiguously to the paper): " + " ".join(left_out))
    blocks.append(Table(["", "paper", "ours (this run)"], suite_rows))
    return Section(PAPER_SECTION, blocks)


def resolve_episode_choices(
    doc: Mapping[str, Any], folder: Path, choices: Sequence[EpisodeChoice]
) -> list[_ChosenTrace]:
    """The traces of the chosen episodes, one per (choice, severity); EpisodeChoiceError (one line)
    for a choice that is not in the run or whose episode left no trace with a step."""
    eps = doc["episodes"]
    sevs = _severities(eps)
    out: list[_ChosenTrace] = []
    for c in choices:
        found = [
            r
            for r in eps
            if r["task"] == c.task
            and r["stage"] == c.stage
            and int(r["seed"]) == c.seed
            and (
                c.severity is None
                or (r.get("severity") is not None and math.isclose(float(r["severity"]), c.severity))
            )
        ]
        if not found:
            seeds = sorted({int(r["seed"]) for r in eps})
            held = (
                f"tasks {', '.join(dict.fromkeys(r['task'] for r in eps))}; "
                f"stages {', '.join(dict.fromkeys(r['stage'] for r in eps))}; "
                f"seeds {seeds[0]}-{seeds[-1]}"
                + (f"; severities {', '.join(f'{s:g}' for s in sevs)}" if sevs else "")
            )
            raise EpisodeChoiceError(f"{c.label()}: not in the run {folder} (it holds {held})")
        for r in found:
            sev = None if r.get("severity") is None else float(r["severity"])
            sub = folder if len(sevs) <= 1 or sev is None else folder / f"severity_{sev:g}"
            path = sub / "traces" / f"{c.task}_{c.stage}_{c.seed}.npz"
            where = "" if len(sevs) <= 1 or sev is None else f" at severity {sev:g}"
            if not path.exists():
                raise EpisodeChoiceError(f"{c.label()}: no trace{where} ({path} does not exist)")
            if not len(plots.load_trace(path)["time_s"]):
                raise EpisodeChoiceError(f"{c.label()}: the episode{where} ended before its first step")
            out.append(_ChosenTrace(c, sev, str(r.get("outcome", "-")), path))
    return out


def _chosen_profiles_section(
    doc: Mapping[str, Any], chosen: Sequence[_ChosenTrace], fig_dir: Path
) -> Section:
    """One profile figure per chosen episode (``--episodes``), in the order chosen."""
    sevs = _severities(doc["episodes"])
    limit = doc["meta"].get("force_limit_n", 30.0)
    labels = dict.fromkeys(ch.choice.label() for ch in chosen)
    blocks: list[str | Table | FigureRef] = [f"Episodes chosen with `--episodes`: {', '.join(labels)}."]
    for ch in chosen:
        c = ch.choice
        several = len(sevs) > 1 and ch.severity is not None
        tag = f"_severity_{ch.severity:g}" if several else ""
        what = f"{c.task} {c.stage}, seed {c.seed}" + (f", severity {ch.severity:g}" if several else "")
        fig = plots.plot_trace(
            plots.load_trace(ch.path),
            fig_dir / f"{c.task}_{c.stage}_{c.seed}{tag}_profile.png",
            f"{what} ({ch.outcome})",
            force_limit_n=limit,
        )
        blocks.append(
            FigureRef(
                fig, f"{what}, {ch.outcome}: |F| per axis and applied stiffness; background: coach phase."
            )
        )
    return Section("Force and stiffness profiles", blocks)


def _profiles_section(doc: Mapping[str, Any], folder: Path, fig_dir: Path) -> Section | None:
    eps = doc["episodes"]
    sevs = _severities(eps)
    limit = doc["meta"].get("force_limit_n", 30.0)
    blocks: list[str | Table | FigureRef] = []
    for sev in sevs or [None]:
        sub = folder if len(sevs) <= 1 else folder / f"severity_{sev:g}"
        sel = [r for r in eps if sev is None or r.get("severity") is None or float(r["severity"]) == sev]
        for task in dict.fromkeys(r["task"] for r in sel):
            seed = min(r["seed"] for r in sel if r["task"] == task)
            traces = {}
            for stage in STAGES:
                path = sub / "traces" / f"{task}_{stage}_{seed}.npz"
                if path.exists():
                    tr = plots.load_trace(path)
                    if len(tr["time_s"]):
                        traces[stage] = tr
            if not traces:
                continue
            tag = "" if len(sevs) <= 1 else f"_severity_{sev:g}"
            fig = plots.plot_task_comparison(
                task, traces, fig_dir / f"{task}{tag}_profile.png", force_limit_n=limit
            )
            what = f"{task}, seed {seed}" + ("" if len(sevs) <= 1 else f", severity {sev:g}")
            blocks.append(
                FigureRef(fig, f"{what}: |F| per axis and applied stiffness; background: coach phase.")
            )
    return Section("Force and stiffness profiles", blocks) if blocks else None


def _robustness_section(doc: Mapping[str, Any], fig_dir: Path) -> Section | None:
    eps = doc["episodes"]
    if len(_severities(eps)) < 2:
        return None
    sev_of = {r["policy"]: float(r["severity"]) for r in eps if r.get("severity") is not None}
    fig = plots.plot_robustness(doc["summary"], sev_of, fig_dir / "robustness.png")
    return Section(
        "Robustness to the stand-in's errors",
        [FigureRef(fig, "Success and force-violation rate against severity; bands: Wilson 95%.")],
    )


def build_sections(
    doc: Mapping[str, Any],
    folder: Path,
    fig_dir: Path,
    episodes: Sequence[EpisodeChoice] | None = None,
) -> list[Section]:
    """Every section of the report for a results document (figures are written to ``fig_dir``).

    ``episodes``: the episodes whose profiles are drawn (None: each task's first seed, both
    stages); every one is checked against the run before any figure is written.
    """
    if not doc["episodes"]:
        raise ValueError(f"{folder}: the results hold no episode, nothing to report")
    chosen = resolve_episode_choices(doc, folder, episodes) if episodes else None
    fig_dir.mkdir(parents=True, exist_ok=True)
    sections = [
        _run_section(doc, folder),
        _success_section(doc, fig_dir),
        _outcome_section(doc, fig_dir),
        _paired_section(doc),
        _paper_section(doc),
        _stiffness_section(doc, fig_dir),
        _robustness_section(doc, fig_dir),
        _chosen_profiles_section(doc, chosen, fig_dir) if chosen else _profiles_section(doc, folder, fig_dir),
    ]
    return [s for s in sections if s is not None]


# ---------------------------------------------------------------------------------------------- render


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render_markdown(title: str, sections: Sequence[Section], folder: Path) -> str:
    """The report as Markdown; figures linked relative to ``folder``."""
    out = [f"# {title}", ""]
    for sec in sections:
        out += [f"## {sec.title}", ""]
        for block in sec.blocks:
            if isinstance(block, Table):
                out.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
                out.append("|" + "---|" * len(block.header))
                out += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
            elif isinstance(block, FigureRef):
                rel = os.path.relpath(block.path, folder)
                out.append(f"![{block.caption}]({Path(rel).as_posix()})")
                out.append("")
                out.append(f"*{block.caption}*")
            else:
                out.append(block)
            out.append("")
    return "\n".join(out)


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; padding: 0 1.5em; max-width: 1200px; }
body { color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
th { background: #f0f0f0; } tr:nth-child(even) td { background: #fafafa; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.85em; color: #555; }
code { background: #f3f3f3; padding: 0 3px; }
"""

# Sets document.title once every image has decoded: what a headless browser (the test) can read.
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (im) { return im.complete && im.naturalWidth > 0; }).length;
  var want = parseInt(document.body.getAttribute('data-figures'), 10);
  var ready = ok === imgs.length && imgs.length === want;
  document.title = (ready ? 'report ready: ' : 'report broken: ') + ok + '/' + want + ' images';
});
"""


def _inline_code(text: str) -> str:
    """Escape, then show `backticked` words as code (the one Markdown feature our paragraphs use)."""
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def render_html(title: str, sections: Sequence[Section]) -> str:
    """The report as one self-contained HTML page: images inlined as base64 PNG data URLs."""
    n_fig = sum(isinstance(b, FigureRef) for s in sections for b in s.blocks)
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style>",
        f"<script>{_SCRIPT}</script>",
        f'</head><body data-figures="{n_fig}">',
        f"<h1>{html.escape(title)}</h1>",
    ]
    for sec in sections:
        out.append(f"<h2>{html.escape(sec.title)}</h2>")
        for block in sec.blocks:
            if isinstance(block, Table):
                head = "".join(f"<th>{html.escape(h)}</th>" for h in block.header)
                body = "".join(
                    "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>"
                    for row in block.rows
                )
                thead = f"<thead><tr>{head}</tr></thead>" if any(block.header) else ""
                out.append(f"<table>{thead}<tbody>{body}</tbody></table>")
            elif isinstance(block, FigureRef):
                data = base64.b64encode(block.path.read_bytes()).decode("ascii")
                cap = html.escape(block.caption)
                out.append(
                    f'<figure><img alt="{cap}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{cap}</figcaption></figure>"
                )
            else:
                out.append(f"<p>{_inline_code(block)}</p>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def write_report(
    results_dir: str | os.PathLike[str],
    warn: Any = None,
    episodes: Sequence[EpisodeChoice] | str | None = None,
) -> ReportFiles:
    """Write ``report.md``, ``report.html`` and the figures (``report/*.png``) of a results folder.

    ``episodes``: whose force/stiffness profiles to draw, as choices or the ``--episodes`` text
    ``TASK:STAGE:SEED[:SEVERITY],...`` (None: each task's first seed). Raises ValueError (a one-line
    CLI error) when the folder holds no results or journal; EpisodeChoiceError (a ValueError) for a
    chosen episode that is malformed or not in the run, before anything is written.
    """
    folder = Path(results_dir)
    choices = parse_episode_choices(episodes) if isinstance(episodes, str) else episodes
    doc = load_run(folder, warn)
    fig_dir = folder / FIGURE_DIR
    sections = build_sections(doc, folder, fig_dir, choices)
    title = f"compliantvla evaluation: {folder.resolve().name}"
    md_path, html_path = folder / REPORT_MD, folder / REPORT_HTML
    md, page = render_markdown(title, sections, folder), render_html(title, sections)
    _atomic_write(md_path, lambda f: f.write(md))
    _atomic_write(html_path, lambda f: f.write(page))
    figures = [b.path for s in sections for b in s.blocks if isinstance(b, FigureRef)]
    return ReportFiles(md_path, html_path, figures)
