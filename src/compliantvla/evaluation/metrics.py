"""Metrics over episode records: pure functions over plain data (no simulator, no I/O).

An *episode record* is a plain dict, one per (task, policy, stage, seed) episode (SPEC.md section 3):

=========================  ====================================================================
key                        meaning
=========================  ====================================================================
``task``                   task id or name, str
``policy``                 policy name, str
``coach``                  coach name, str ("none" for the baseline)
``stage``                  ``"baseline"`` (benchmark controller) or ``"adaptor"`` (VIC + coach)
``seed``                   int; the same seed gives the same initial state in both stages
``outcome``                ``"success"`` | ``"force_violation"`` | ``"timeout"`` | ``"error"`` |
                           ``"task_failure"`` (the task's own failure rule, e.g. the box tipped)
``peak_force_n``           [fx, fy, fz]: max |F| per axis over the episode [N]
``violation_samples``      int: samples with any |F_axis| > limit, at the verdict rate
``steps``                  int: env steps executed
``time_to_success_s``      optional float | None [s]
``mean_contact_force_n``   optional float | None: mean |F| while in contact [N]
``stiffness_by_phase``     optional {phase: {"mean": [kx, ky, kz], "min": [...], "max": [...],
                           "samples": int}} [N/m]
``force_violation_physics`` optional bool: the force verdict at the 1 kHz physics rate, recorded
                           beside the env-rate verdict that decided ``outcome``
=========================  ====================================================================

Missing or non-finite optional values are skipped, never counted as zero.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

# The stage and outcome names (formats.Stage, formats.Outcome): SPEC.md section 3 names the first four
# outcomes; protocol.py adds "task_failure" (the task's own failure rule).
from compliantvla.formats import OUTCOMES, STAGES, Outcome, Stage


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% for the default z = 1.96).

    Returns (lo, hi) in [0, 1]; n = 0 gives the uninformative (0.0, 1.0). Unlike the normal
    approximation it stays inside [0, 1] and is not degenerate at 0/n or n/n (0/10 -> (0, 0.278)).
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, center - half)
    hi = 1.0 if successes == n else min(1.0, center + half)
    return (lo, hi)


def _finite_float(value: Any) -> float | None:
    """``value`` as a float, or None if it is missing or not finite."""
    if value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def _check_record(rec: dict[str, Any]) -> None:
    for key in ("task", "policy", "stage", "seed", "outcome"):
        if key not in rec:
            raise ValueError(f"episode record lacks {key!r}: {rec!r}")
    if rec["stage"] not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {rec['stage']!r}")
    if rec["outcome"] not in OUTCOMES:
        raise ValueError(f"outcome must be one of {OUTCOMES}, got {rec['outcome']!r}")


def _group(records: Iterable[dict[str, Any]]) -> dict[tuple[str, str], dict[str, list[dict[str, Any]]]]:
    """Records by (task, policy), then stage; tasks and policies in order of first appearance."""
    groups: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = {}
    task_order: dict[str, int] = {}
    for rec in records:
        _check_record(rec)
        task_order.setdefault(rec["task"], len(task_order))
        groups.setdefault((rec["task"], rec["policy"]), {s: [] for s in STAGES})[rec["stage"]].append(rec)
    # Stable sort by task's first appearance keeps each task's policies in their first-appearance order.
    return dict(sorted(groups.items(), key=lambda kv: task_order[kv[0][0]]))


def _peak_axes_n(rec: dict[str, Any]) -> np.ndarray | None:
    """The record's peak |F| per axis (3,) [N], or None if absent or malformed."""
    peak = rec.get("peak_force_n")
    if peak is None:
        return None
    arr = np.abs(np.asarray(peak, dtype=np.float64).reshape(-1))
    return arr[:3] if arr.size >= 3 else None


def aggregate_stiffness_by_phase(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Pool per-episode stiffness statistics per phase.

    mean: the episodes' means weighted by their sample counts; min/max: elementwise extremes;
    samples: the total. Phases with no samples are left out. Units as recorded (N/m).
    """
    acc: dict[str, dict[str, Any]] = {}
    for rec in records:
        for phase, stats in (rec.get("stiffness_by_phase") or {}).items():
            samples = int(stats.get("samples", 0) or 0)
            if samples <= 0 or stats.get("mean") is None:
                continue
            mean = np.asarray(stats["mean"], dtype=np.float64)
            lo = np.asarray(stats.get("min", mean), dtype=np.float64)
            hi = np.asarray(stats.get("max", mean), dtype=np.float64)
            a = acc.get(phase)
            if a is None:
                acc[phase] = {"sum": mean * samples, "min": lo.copy(), "max": hi.copy(), "samples": samples}
            else:
                a["sum"] = a["sum"] + mean * samples
                a["min"] = np.minimum(a["min"], lo)
                a["max"] = np.maximum(a["max"], hi)
                a["samples"] += samples
    return {
        phase: {
            "mean": (a["sum"] / a["samples"]).tolist(),
            "min": a["min"].tolist(),
            "max": a["max"].tolist(),
            "samples": a["samples"],
        }
        for phase, a in acc.items()
    }


def _summarize_group(task: str, policy: str, stage: str, recs: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(recs)
    counts = {o: sum(1 for r in recs if r["outcome"] == o) for o in OUTCOMES}
    successes = counts["success"]
    lo, hi = wilson_interval(successes, n)

    peaks = [p for p in (_peak_axes_n(r) for r in recs) if p is not None and np.all(np.isfinite(p))]
    peak_axis = np.median(np.stack(peaks), axis=0).tolist() if peaks else None
    contact = [f for f in (_finite_float(r.get("mean_contact_force_n")) for r in recs) if f is not None]
    tts = [
        t
        for t in (_finite_float(r.get("time_to_success_s")) for r in recs if r["outcome"] == "success")
        if t is not None
    ]
    physics = [
        bool(r["force_violation_physics"]) for r in recs if r.get("force_violation_physics") is not None
    ]

    row: dict[str, Any] = {
        "task": task,
        "policy": policy,
        "stage": stage,
        "coaches": sorted({str(r.get("coach", "")) for r in recs}),
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n,
        "success_ci95": [lo, hi],
    }
    for o in OUTCOMES[1:]:
        row[f"{o}_rate"] = counts[o] / n
    for o in OUTCOMES:
        row[f"{o}_count"] = counts[o]
    row.update(
        {
            "median_peak_force_n": _median([float(p.max()) for p in peaks]),
            "median_peak_force_axis_n": peak_axis,
            "mean_contact_force_n": float(np.mean(contact)) if contact else None,
            "median_time_to_success_s": _median(tts),
            "median_steps": _median([float(r["steps"]) for r in recs if r.get("steps") is not None]),
            "physics_rate_episodes": len(physics),
            "physics_rate_violations": sum(physics),
            "physics_rate_violation_rate": (sum(physics) / len(physics)) if physics else None,
            "stiffness_by_phase": aggregate_stiffness_by_phase(recs),
        }
    )
    return row


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary row per (task, policy, stage), in a stable order.

    Order: tasks in order of first appearance, each task's policies in order of first appearance,
    "baseline" before "adaptor"; a stage with no episodes gets no row.

    Row keys (forces in N, times in s, stiffness in N/m):

    - task, policy, stage, coaches (sorted coach names seen), episodes, successes, success_rate,
      success_ci95 [lo, hi] (Wilson 95%);
    - ``<outcome>_rate`` for force_violation, timeout, error, task_failure; ``<outcome>_count``
      for every outcome in ``OUTCOMES``;
    - median_peak_force_n (median over episodes of the largest axis peak),
      median_peak_force_axis_n [3] (per-axis medians);
    - mean_contact_force_n (mean over episodes that report it, else None);
    - median_time_to_success_s (over successes; None without), median_steps;
    - physics_rate_episodes, physics_rate_violations, physics_rate_violation_rate (the 1 kHz
      verdict, over episodes that record it; the rate is None without);
    - stiffness_by_phase (see ``aggregate_stiffness_by_phase``).

    Raises ValueError on an unknown stage or outcome, or a record missing a key it is grouped by.
    """
    rows = []
    for (task, policy), by_stage in _group(records).items():
        for stage in STAGES:
            if by_stage[stage]:
                rows.append(_summarize_group(task, policy, stage, by_stage[stage]))
    return rows


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts (binomial, p = 0.5).

    1.0 when there are no discordant pairs.
    """
    m = only_a + only_b
    if m == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(m, i) for i in range(k + 1)) / 2.0**m
    return min(1.0, 2.0 * tail)


def paired_differences(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (task, policy): baseline and adaptor episodes paired by seed; adaptor minus baseline.

    Only seeds run in both stages count. Row keys: task, policy, n_pairs, unpaired_seeds (seeds run
    in one stage only), baseline_success_rate, adaptor_success_rate, success_rate_diff,
    only_adaptor_succeeded, only_baseline_succeeded, both_succeeded, neither_succeeded,
    baseline_force_violation_rate, adaptor_force_violation_rate, force_violation_rate_diff,
    mcnemar_p (exact, on the discordant pairs). Rates and differences are fractions in [-1, 1];
    they are None when n_pairs is 0. Order as in ``summarize``.

    Raises ValueError if a seed occurs twice in one (task, policy, stage): pairing would be
    ambiguous (e.g. records from several severities merged; split them first).
    """
    rows = []
    for (task, policy), by_stage in _group(records).items():
        by_seed: dict[str, dict[Any, dict[str, Any]]] = {}
        for stage in STAGES:
            seen: dict[Any, dict[str, Any]] = {}
            for rec in by_stage[stage]:
                if rec["seed"] in seen:
                    raise ValueError(
                        f"seed {rec['seed']!r} occurs twice for task={task!r}, policy={policy!r}, "
                        f"stage={stage!r}: cannot pair by seed"
                    )
                seen[rec["seed"]] = rec
            by_seed[stage] = seen
        base, adap = by_seed[Stage.BASELINE], by_seed[Stage.ADAPTOR]
        seeds = [s for s in base if s in adap]
        n = len(seeds)
        b_ok = [base[s]["outcome"] == "success" for s in seeds]
        a_ok = [adap[s]["outcome"] == "success" for s in seeds]
        b_fv = sum(base[s]["outcome"] == Outcome.FORCE_VIOLATION for s in seeds)
        a_fv = sum(adap[s]["outcome"] == Outcome.FORCE_VIOLATION for s in seeds)
        only_a = sum(a and not b for a, b in zip(a_ok, b_ok, strict=True))
        only_b = sum(b and not a for a, b in zip(a_ok, b_ok, strict=True))

        def rate(k: int, n: int = n) -> float | None:
            return k / n if n else None

        rows.append(
            {
                "task": task,
                "policy": policy,
                "n_pairs": n,
                "unpaired_seeds": len(set(base) ^ set(adap)),
                "baseline_success_rate": rate(sum(b_ok)),
                "adaptor_success_rate": rate(sum(a_ok)),
                "success_rate_diff": rate(sum(a_ok) - sum(b_ok)),
                "only_adaptor_succeeded": only_a,
                "only_baseline_succeeded": only_b,
                "both_succeeded": sum(a and b for a, b in zip(a_ok, b_ok, strict=True)),
                "neither_succeeded": sum(not a and not b for a, b in zip(a_ok, b_ok, strict=True)),
                "baseline_force_violation_rate": rate(b_fv),
                "adaptor_force_violation_rate": rate(a_fv),
                "force_violation_rate_diff": rate(a_fv - b_fv),
                "mcnemar_p": mcnemar_exact_p(only_a, only_b),
            }
        )
    return rows
