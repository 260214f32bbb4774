"""Figures: episode traces, baseline-vs-adaptor comparisons, outcome bars. PNG files only.

Rendering uses matplotlib's Agg canvas on ``matplotlib.figure.Figure`` objects, never pyplot: no
window, no global backend switch in the caller's process, safe in worker processes and threads.

A *trace* is a dict of equal-length numpy arrays sampled at the env step rate:

======================  =======  ============================================================
key                     shape    meaning
======================  =======  ============================================================
``time_s``              (T,)     time since episode start [s]
``wrench_n``            (T, 6)   measured wrench [Fx, Fy, Fz, Tx, Ty, Tz] [N, N m]
``stiffness_n_per_m``   (T, 3)   translational stiffness actually applied (kx, ky, kz) [N/m]
``damping_ns_per_m``    (T, 3)   translational damping [N s/m]
``alpha``               (T, 3)   force-adaptive factor in [0.2, 1]
``phase``               (T,)     str: "Free_motion" | "Approaching" | "Contact" | "Retreat", or
                                 "" / "none" (baseline: no coach, no shading)
``ee_pos_m``            (T, 3)   end-effector position [m]
``target_pos_m``        (T, 3)   commanded target position [m]
======================  =======  ============================================================

The plots here need ``time_s``, ``wrench_n``, ``stiffness_n_per_m`` and ``phase``; the other keys
are checked for length when present.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from compliantvla.evaluation.metrics import wilson_interval
from compliantvla.evaluation.report import read_npz
from compliantvla.formats import STAGES, Stage

FORCE_LIMIT_N = 30.0
# The coach's phases (coach.base.Phase values), one fixed colour each, light enough to sit behind curves.
PHASE_COLORS: dict[str, str] = {
    "Free_motion": "#cfe3f7",  # light blue
    "Approaching": "#fde7b8",  # light amber
    "Contact": "#f8c9c4",  # light red
    "Retreat": "#cdebc9",  # light green
}
NO_PHASE = frozenset({"", "none", "None"})
AXIS_COLORS = ("tab:red", "tab:green", "tab:blue")  # x, y, z
STIFFNESS_STYLES = ("-", "--", "-.")  # x, y, z
STAGE_COLORS = {Stage.BASELINE.value: "#8c8c8c", Stage.ADAPTOR.value: "#1f77b4"}
REQUIRED_KEYS = ("time_s", "wrench_n", "stiffness_n_per_m", "phase")
OPTIONAL_KEYS = ("damping_ns_per_m", "alpha", "ee_pos_m", "target_pos_m")


def _check_trace(trace: Mapping[str, Any]) -> int:
    """Validate a trace; return its length T."""
    missing = [k for k in REQUIRED_KEYS if k not in trace]
    if missing:
        raise ValueError(f"trace lacks {missing}; has {sorted(trace)}")
    n = len(np.asarray(trace["time_s"]))
    if n == 0:
        raise ValueError("trace is empty")
    for key in REQUIRED_KEYS + OPTIONAL_KEYS:
        if key in trace and len(trace[key]) != n:
            raise ValueError(f"trace[{key!r}] has {len(trace[key])} samples, time_s has {n}")
    if np.asarray(trace["wrench_n"]).reshape(n, -1).shape[1] < 3:
        raise ValueError("trace['wrench_n'] needs at least the 3 force columns")
    return n


def load_trace(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A trace saved as ``.npz`` (``run``'s trace.npz, ``eval``'s traces/*.npz), read for plotting.

    A truncated or corrupt file is a ``ValueError`` naming it (the CLI's one-line error, exit 2);
    ``plot_trace`` checks the keys.
    """
    return read_npz(path, "trace file")


def phase_spans(time_s: np.ndarray, phase: Sequence[str]) -> list[tuple[str, float, float]]:
    """Contiguous runs of one phase as (phase, t_start, t_end); sample i covers [t_i, t_{i+1}).

    The last sample extends by the median step. Samples with no phase ("" / "none") give no span.
    """
    t = np.asarray(time_s, dtype=np.float64)
    if t.size == 0:
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    edges = np.append(t, t[-1] + dt)
    spans: list[tuple[str, float, float]] = []
    start = 0
    labels = [str(p) for p in phase]
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            if labels[start] not in NO_PHASE:
                spans.append((labels[start], float(edges[start]), float(edges[i])))
            start = i
    return spans


def _shade_phases(ax: Axes, spans: list[tuple[str, float, float]]) -> None:
    for name, t0, t1 in spans:
        ax.axvspan(t0, t1, color=PHASE_COLORS.get(name, "#e6e6e6"), alpha=0.8, lw=0, zorder=0)


def _phase_handles(spans: list[tuple[str, float, float]]) -> list[Patch]:
    present = {name for name, _, _ in spans}
    order = [p for p in PHASE_COLORS if p in present] + sorted(present - PHASE_COLORS.keys())
    return [Patch(facecolor=PHASE_COLORS.get(p, "#e6e6e6"), label=p) for p in order]


def _draw_trace(
    ax_f: Axes, ax_k: Axes, trace: Mapping[str, Any], force_limit_n: float, shade: bool = True
) -> list[Patch]:
    """Draw |F| per axis and the limit on ax_f, kx, ky, kz on ax_k; return the phase legend handles.

    Leaves the y limits to ``_set_ylims`` so axes shared between traces scale to all of them.
    """
    n = _check_trace(trace)
    t = np.asarray(trace["time_s"], dtype=np.float64)
    force = np.abs(np.asarray(trace["wrench_n"], dtype=np.float64).reshape(n, -1)[:, :3])
    k = np.asarray(trace["stiffness_n_per_m"], dtype=np.float64).reshape(n, 3)
    spans = phase_spans(t, trace["phase"]) if shade else []
    for ax in (ax_f, ax_k):
        _shade_phases(ax, spans)
    for i, name in enumerate("xyz"):
        ax_f.plot(t, force[:, i], color=AXIS_COLORS[i], lw=1.2, label=f"|F{name}|")
        # Distinct dashes: equal gains (kx = ky is common) stay visible on top of each other.
        ax_k.plot(t, k[:, i], color=AXIS_COLORS[i], lw=1.4, ls=STIFFNESS_STYLES[i], label=f"k{name}")
    ax_f.axhline(force_limit_n, color="k", ls="--", lw=1.0, label=f"limit {force_limit_n:g} N")
    ax_f.set_ylabel("|F| [N]")
    ax_k.set_ylabel("stiffness [N/m]")
    ax_k.set_xlabel("time [s]")
    ax_f.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
    for ax in (ax_f, ax_k):
        ax.grid(True, alpha=0.3)
    ax_f.legend(loc="upper left", fontsize=8, ncol=4, framealpha=0.9)
    ax_k.legend(loc="upper left", fontsize=8, ncol=3, framealpha=0.9)
    return _phase_handles(spans)


def _finite_max(values: Any, default: float) -> float:
    arr = np.asarray(values, dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(arr.max()) if arr.size else default


def _set_ylims(
    axes_f: Sequence[Axes], axes_k: Sequence[Axes], traces: Sequence[Mapping[str, Any]], force_limit_n: float
) -> None:
    """Force axes from 0 to above the limit and every peak; stiffness axes from 0 to the largest gain."""
    forces = [
        np.asarray(tr["wrench_n"], dtype=np.float64).reshape(len(tr["time_s"]), -1)[:, :3] for tr in traces
    ]
    top_f = max(_finite_max(np.abs(f), 0.0) for f in forces)
    top_k = max(_finite_max(tr["stiffness_n_per_m"], 0.0) for tr in traces)
    for ax in axes_f:
        ax.set_ylim(0.0, 1.15 * max(top_f, force_limit_n))
    for ax in axes_k:
        ax.set_ylim(0.0, 1.15 * top_k if top_k > 0 else 1.0)


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)  # attach an Agg canvas: no pyplot, no GUI
    fig.savefig(out, dpi=dpi, format="png")
    return out


def plot_trace(
    trace: Mapping[str, Any],
    path: str | os.PathLike[str],
    title: str,
    force_limit_n: float = FORCE_LIMIT_N,
    dpi: int = 120,
) -> Path:
    """Plot one episode: |Fx|, |Fy|, |Fz| with the dashed force limit on top, kx, ky, kz below.

    Both axes share time; the background is shaded by the coach's phase (one fixed colour per
    phase, ``PHASE_COLORS``, with a legend), as in the paper's real-robot figures. Saves a PNG at
    ``path`` (parent folders created) and returns its path.
    """
    fig = Figure(figsize=(9.0, 5.5), layout="constrained")
    ax_f, ax_k = fig.subplots(2, 1, sharex=True)
    handles = _draw_trace(ax_f, ax_k, trace, force_limit_n)
    _set_ylims([ax_f], [ax_k], [trace], force_limit_n)
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, title="phase")
    fig.suptitle(title)
    return _save(fig, path, dpi)


def plot_task_comparison(
    task: str,
    traces: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike[str],
    force_limit_n: float = FORCE_LIMIT_N,
    dpi: int = 120,
) -> Path:
    """Baseline (left) vs adaptor (right) of one task and seed: force on top, stiffness below.

    ``traces`` maps "baseline" and/or "adaptor" to a trace; a missing stage leaves its column
    marked "no trace". The force axes share their y range so the two peaks compare at a glance;
    phase shading is drawn on the adaptor only (the baseline has no coach). Returns the PNG path.
    """
    unknown = set(traces) - set(STAGES)
    if unknown or not traces:
        raise ValueError(f"traces must map 'baseline' and/or 'adaptor' to a trace, got keys {sorted(traces)}")
    fig = Figure(figsize=(12.0, 5.5), layout="constrained")
    axes = fig.subplots(2, 2, sharex="col", sharey="row")
    handles: list[Patch] = []
    for col, stage in enumerate(STAGES):
        ax_f, ax_k = axes[0, col], axes[1, col]
        ax_f.set_title(stage)
        if stage not in traces:
            for ax in (ax_f, ax_k):
                ax.text(0.5, 0.5, "no trace", ha="center", va="center", transform=ax.transAxes, color="0.4")
            continue
        handles = (
            _draw_trace(ax_f, ax_k, traces[stage], force_limit_n, shade=(stage == Stage.ADAPTOR)) or handles
        )
    _set_ylims(axes[0], axes[1], list(traces.values()), force_limit_n)
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, title="phase")
    fig.suptitle(f"{task}: baseline vs adaptor")
    return _save(fig, path, dpi)


def plot_outcomes(
    summary_rows: Sequence[Mapping[str, Any]], path: str | os.PathLike[str], dpi: int = 120
) -> Path:
    """Grouped bars per task (and policy): baseline vs adaptor success rate, force-violation rate.

    Top: success rate with its Wilson 95% interval as error bars. Bottom: force-violation rate with
    its Wilson interval. Rows are ``metrics.summarize`` output. Returns the PNG path.
    """
    if not summary_rows:
        raise ValueError("no summary rows to plot")
    groups: list[tuple[str, str]] = list(dict.fromkeys((r["task"], r["policy"]) for r in summary_rows))
    several_policies = len({p for _, p in groups}) > 1
    labels = [f"{t}\n{p}" if several_policies else str(t) for t, p in groups]
    by_key = {(r["task"], r["policy"], r["stage"]): r for r in summary_rows}

    fig = Figure(figsize=(max(6.0, 1.3 * len(groups) + 2.0), 6.0), layout="constrained")
    ax_s, ax_v = fig.subplots(2, 1, sharex=True)
    x = np.arange(len(groups), dtype=np.float64)
    width = 0.38
    for j, stage in enumerate(STAGES):
        rows = [by_key.get((t, p, stage)) for t, p in groups]
        present = [i for i, r in enumerate(rows) if r is not None]
        if not present:
            continue
        xs = x[present] + (j - 0.5) * width
        for ax, rate_of, ci_of in (
            (ax_s, lambda r: r["success_rate"], lambda r: r["success_ci95"]),
            (
                ax_v,
                lambda r: r["force_violation_rate"],
                lambda r: wilson_interval(r["force_violation_count"], r["episodes"]),
            ),
        ):
            rates = np.array([rate_of(rows[i]) for i in present])
            ci = np.array([ci_of(rows[i]) for i in present], dtype=np.float64).reshape(-1, 2)
            yerr = np.clip(np.vstack([rates - ci[:, 0], ci[:, 1] - rates]), 0.0, None)
            ax.bar(
                xs,
                rates,
                width,
                yerr=yerr,
                capsize=3,
                color=STAGE_COLORS[stage],
                label=stage,
                error_kw={"lw": 1.0},
            )
    ax_s.set_ylabel("success rate")
    ax_v.set_ylabel("force-violation rate")
    for ax in (ax_s, ax_v):
        ax.set_ylim(0.0, 1.2)  # headroom for the legend above a 100% bar
        ax.set_yticks(np.linspace(0.0, 1.0, 6))
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(loc="upper left", fontsize=8, ncol=2)
    ax_v.set_xticks(x, labels)
    fig.suptitle("Outcomes per task (error bars: Wilson 95%)")
    return _save(fig, path, dpi)


def plot_robustness(
    summary_rows: Sequence[Mapping[str, Any]],
    severities: Mapping[str, float],
    path: str | os.PathLike[str],
    dpi: int = 120,
) -> Path:
    """The headline figure: success and force-violation rates against the stand-in's severity.

    One column per task, baseline vs adaptor, Wilson 95% bands. ``severities`` maps each summary
    row's ``policy`` name to its severity (the policy name carries it, e.g. ``scripted-R1(severity=1)``).
    """
    rows = [r for r in summary_rows if r["policy"] in severities]
    if not rows:
        raise ValueError("no summary rows with a known severity")
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig = Figure(figsize=(4.2 * len(tasks), 5.5), layout="constrained")
    axes = np.asarray(fig.subplots(2, len(tasks), sharex=True, squeeze=False))
    for c, task in enumerate(tasks):
        for stage in STAGES:
            sel = sorted(
                (r for r in rows if r["task"] == task and r["stage"] == stage),
                key=lambda r: severities[r["policy"]],
            )
            if not sel:
                continue
            sev = np.array([severities[r["policy"]] for r in sel])
            for ax, count_key, rate_key in (
                (axes[0, c], "successes", "success_rate"),
                (axes[1, c], "force_violation_count", "force_violation_rate"),
            ):
                rate = np.array([r[rate_key] for r in sel])
                ci = np.array([wilson_interval(int(r[count_key]), int(r["episodes"])) for r in sel])
                ax.plot(sev, rate, "o-", color=STAGE_COLORS[stage], label=stage)
                ax.fill_between(sev, ci[:, 0], ci[:, 1], color=STAGE_COLORS[stage], alpha=0.15)
        axes[0, c].set_title(task)
        axes[1, c].set_xlabel("stand-in severity (0 = clean)")
        for ax in axes[:, c]:
            ax.set_ylim(-0.02, 1.05)
            ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("success rate")
    axes[1, 0].set_ylabel("force-violation rate")
    axes[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle("Robustness to VLA-like errors (bands: Wilson 95%)")
    return _save(fig, path, dpi)


def _short_policy(policy: str) -> str:
    """A policy name short enough for an axis label: a stand-in's severity, else the name."""
    found = re.search(r"severity=([0-9.eE+-]+)", policy)
    return f"sev {found.group(1)}" if found else policy


def plot_success_by_task(
    summary_rows: Sequence[Mapping[str, Any]], path: str | os.PathLike[str], dpi: int = 120
) -> Path:
    """The paper-style bar chart: success rate per task (and policy), baseline vs adaptor side by
    side, Wilson 95% error bars, each bar labelled with its count (``k/n``). Returns the PNG path."""
    if not summary_rows:
        raise ValueError("no summary rows to plot")
    groups: list[tuple[str, str]] = list(dict.fromkeys((r["task"], r["policy"]) for r in summary_rows))
    # per-task stand-ins are named per task (scripted-R1(severity=1), ...): only a second severity or
    # policy needs a label line of its own
    several_policies = len({_short_policy(p) for _, p in groups}) > 1
    labels = [f"{t}\n{_short_policy(p)}" if several_policies else str(t) for t, p in groups]
    by_key = {(r["task"], r["policy"], r["stage"]): r for r in summary_rows}
    fig = Figure(figsize=(max(6.0, 1.3 * len(groups) + 2.0), 4.0), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(groups), dtype=np.float64)
    width = 0.38
    for j, stage in enumerate(STAGES):
        present = [(i, by_key[(t, p, stage)]) for i, (t, p) in enumerate(groups) if (t, p, stage) in by_key]
        if not present:
            continue
        xs = x[[i for i, _ in present]] + (j - 0.5) * width
        rates = np.array([r["success_rate"] for _, r in present], dtype=np.float64)
        ci = np.array([r["success_ci95"] for _, r in present], dtype=np.float64).reshape(-1, 2)
        yerr = np.clip(np.vstack([rates - ci[:, 0], ci[:, 1] - rates]), 0.0, None)
        ax.bar(xs, 100 * rates, width, yerr=100 * yerr, capsize=3, color=STAGE_COLORS[stage], label=stage)
        for xi, (_, r) in zip(xs, present, strict=True):
            ax.text(xi, 2.0, f"{r['successes']}/{r['episodes']}", ha="center", va="bottom", fontsize=7)
    ax.set_ylabel("success rate [%]")
    ax.set_ylim(0.0, 115.0)
    ax.set_yticks(np.linspace(0.0, 100.0, 6))
    ax.set_xticks(x, labels)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    fig.suptitle("Success per task, baseline vs adaptor (error bars: Wilson 95%)")
    return _save(fig, path, dpi)


# the outcome names (formats.OUTCOMES) and a colour each, for the stacked breakdown
OUTCOME_COLORS: dict[str, str] = {
    "success": "#4caf50",
    "force_violation": "#e53935",
    "timeout": "#ffb300",
    "task_failure": "#8e24aa",
    "error": "#616161",
}


def plot_outcome_breakdown(
    summary_rows: Sequence[Mapping[str, Any]], path: str | os.PathLike[str], dpi: int = 120
) -> Path:
    """Stacked bars, one per (task, policy, stage): the fraction of episodes ending in each outcome;
    a black diamond marks the fraction the 1 kHz verdict would have stopped (where recorded)."""
    if not summary_rows:
        raise ValueError("no summary rows to plot")
    fig = Figure(figsize=(max(6.0, 0.7 * len(summary_rows) + 2.5), 4.2), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(summary_rows), dtype=np.float64)
    bottom = np.zeros(len(summary_rows))
    for outcome, color in OUTCOME_COLORS.items():
        frac = np.array([r.get(f"{outcome}_count", 0) / max(1, r["episodes"]) for r in summary_rows])
        if frac.any():
            ax.bar(x, 100 * frac, 0.7, bottom=100 * bottom, color=color, label=outcome)
        bottom += frac
    phys = [(i, r["physics_rate_violation_rate"]) for i, r in enumerate(summary_rows)]
    phys = [(i, v) for i, v in phys if v is not None]
    if phys:
        ax.plot([i for i, _ in phys], [100 * v for _, v in phys], "kD", ms=5, label="1 kHz verdict trips")
    ax.set_xticks(x, [f"{r['task']}\n{r['stage']}" for r in summary_rows], fontsize=8)
    ax.set_ylabel("episodes [%]")
    ax.set_ylim(0.0, 125.0)
    ax.set_yticks(np.linspace(0.0, 100.0, 6))
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    fig.suptitle("How the episodes ended")
    return _save(fig, path, dpi)


def plot_stiffness_by_phase(
    summary_rows: Sequence[Mapping[str, Any]], path: str | os.PathLike[str], dpi: int = 120
) -> Path:
    """Mean applied stiffness kx, ky, kz per coach phase, one panel per (task, policy) with adaptor
    episodes; whiskers span the min..max seen. Raises ValueError when no row has phases."""
    rows = [r for r in summary_rows if r["stage"] == Stage.ADAPTOR and r.get("stiffness_by_phase")]
    if not rows:
        raise ValueError("no adaptor rows with stiffness per phase")
    ncols = min(4, len(rows))  # wrap: many (task, policy) panels side by side get unreadable
    nrows = -(-len(rows) // ncols)
    fig = Figure(figsize=(max(7.0, 4.0 * ncols + 1.0), 3.4 * nrows + 0.4), layout="constrained")
    grid = np.asarray(fig.subplots(nrows, ncols, squeeze=False))
    axes = grid.reshape(-1)
    for ax in axes[len(rows) :]:
        ax.set_visible(False)
    for ax, row in zip(axes, rows, strict=False):
        stats = row["stiffness_by_phase"]
        phases = [p for p in PHASE_COLORS if p in stats] + sorted(set(stats) - PHASE_COLORS.keys())
        x = np.arange(len(phases), dtype=np.float64)
        for a, name in enumerate("xyz"):
            mean = np.array([stats[p]["mean"][a] for p in phases])
            lo = np.array([stats[p]["min"][a] for p in phases])
            hi = np.array([stats[p]["max"][a] for p in phases])
            yerr = np.clip(np.vstack([mean - lo, hi - mean]), 0.0, None)
            ax.bar(
                x + (a - 1) * 0.26, mean, 0.26, yerr=yerr, capsize=2, color=AXIS_COLORS[a], label=f"k{name}"
            )
        ax.set_xticks(x, [p.replace("_", " ") for p in phases], fontsize=8)
        ax.set_title(f"{row['task']} ({_short_policy(row['policy'])})", fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
    for ax in grid[:, 0]:
        ax.set_ylabel("stiffness [N/m]")
    axes[0].legend(fontsize=8)
    fig.suptitle("Adaptor: stiffness per phase (bars: mean, whiskers: min..max)")
    return _save(fig, path, dpi)
