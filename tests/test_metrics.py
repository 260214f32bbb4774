"""Evaluation metrics: Wilson interval, per-(task, policy, stage) summary, seed pairing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from compliantvla.evaluation.metrics import (
    OUTCOMES,
    mcnemar_exact_p,
    paired_differences,
    summarize,
    wilson_interval,
)


def rec(task: str, stage: str, seed: int, outcome: str, **kw: object) -> dict:
    """A minimal episode record; keyword arguments override or add fields."""
    r = {
        "task": task,
        "stage": stage,
        "seed": seed,
        "outcome": outcome,
        "peak_force_n": [1.0, 2.0, 3.0],
        "violation_samples": 0,
        "steps": 100,
        "policy": "scripted",
        "coach": "rules" if stage == "adaptor" else "none",
    }
    r.update(kw)
    return r


# -------------------------------------------------------------------------------------------- Wilson


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [
        (7, 10, 0.3968, 0.8922),
        (0, 10, 0.0, 0.2775),
        (10, 10, 0.7225, 1.0),
        (1, 2, 0.0945, 0.9055),
        (50, 100, 0.4038, 0.5962),
    ],
)
def test_wilson_known_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)


def test_wilson_properties() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for n in (1, 5, 37):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
            # Symmetry: k successes mirror n - k failures.
            lo2, hi2 = wilson_interval(n - k, n)
            assert lo == pytest.approx(1.0 - hi2) and hi == pytest.approx(1.0 - lo2)
    # Wider z, wider interval; more data, narrower interval.
    assert wilson_interval(7, 10, z=2.58)[0] < wilson_interval(7, 10)[0]
    assert np.diff(wilson_interval(70, 100)) < np.diff(wilson_interval(7, 10))


@pytest.mark.parametrize(("k", "n"), [(-1, 5), (6, 5), (0, -1)])
def test_wilson_rejects_impossible_counts(k: int, n: int) -> None:
    with pytest.raises(ValueError):
        wilson_interval(k, n)


# ------------------------------------------------------------------------------------------ summarize


def test_summary_order_counts_and_rates() -> None:
    records = [
        rec("T4", "adaptor", 0, "success"),  # adaptor seen first: baseline must still come first
        rec("R1", "baseline", 0, "timeout"),
        rec("T4", "baseline", 0, "force_violation"),
        rec("T4", "baseline", 1, "success"),
        rec("T4", "adaptor", 1, "error"),
        rec("R1", "adaptor", 0, "success"),
        rec("T4", "baseline", 2, "success", policy="pi0"),
    ]
    rows = summarize(records)
    keys = [(r["task"], r["policy"], r["stage"]) for r in rows]
    assert keys == [
        ("T4", "scripted", "baseline"),
        ("T4", "scripted", "adaptor"),
        ("T4", "pi0", "baseline"),
        ("R1", "scripted", "baseline"),
        ("R1", "scripted", "adaptor"),
    ]
    base = rows[0]
    assert base["episodes"] == 2 and base["successes"] == 1 and base["success_rate"] == 0.5
    assert base["success_ci95"] == pytest.approx(list(wilson_interval(1, 2)))
    assert base["force_violation_count"] == 1 and base["force_violation_rate"] == 0.5
    assert base["timeout_rate"] == 0.0 and base["error_rate"] == 0.0
    assert rows[1]["error_count"] == 1 and rows[1]["coaches"] == ["rules"]
    for row in rows:
        assert sum(row[f"{o}_count"] for o in OUTCOMES) == row["episodes"]


def test_summary_forces_times_and_physics_verdict() -> None:
    records = [
        rec(
            "T",
            "baseline",
            0,
            "success",
            peak_force_n=[10.0, -40.0, 5.0],
            time_to_success_s=4.0,
            mean_contact_force_n=10.0,
            force_violation_physics=True,
        ),
        rec(
            "T",
            "baseline",
            1,
            "success",
            peak_force_n=np.array([20.0, 1.0, 2.0]),
            time_to_success_s=6.0,
            mean_contact_force_n=None,
            force_violation_physics=False,
        ),
        rec(
            "T",
            "baseline",
            2,
            "timeout",
            peak_force_n=[1.0, 3.0, 30.0],
            time_to_success_s=99.0,
            mean_contact_force_n=float("nan"),
            force_violation_physics=True,
        ),
        rec("T", "baseline", 3, "error", peak_force_n=[float("nan")] * 3, mean_contact_force_n=20.0),
    ]
    (row,) = summarize(records)
    # Max over axes per episode (|-40| = 40, 20, 30), then the median; the NaN episode is skipped.
    assert row["median_peak_force_n"] == pytest.approx(30.0)
    assert row["median_peak_force_axis_n"] == pytest.approx([10.0, 3.0, 5.0])
    assert row["mean_contact_force_n"] == pytest.approx(15.0)  # None and NaN skipped, not zero
    assert row["median_time_to_success_s"] == pytest.approx(5.0)  # the timeout's time is ignored
    assert row["physics_rate_episodes"] == 3 and row["physics_rate_violations"] == 2
    assert row["physics_rate_violation_rate"] == pytest.approx(2 / 3)


def test_summary_missing_optionals_give_none() -> None:
    (row,) = summarize([rec("T", "adaptor", 0, "timeout"), rec("T", "adaptor", 1, "force_violation")])
    assert row["median_time_to_success_s"] is None
    assert row["mean_contact_force_n"] is None
    assert row["physics_rate_violation_rate"] is None
    assert row["stiffness_by_phase"] == {}


def test_stiffness_by_phase_is_sample_weighted() -> None:
    records = [
        rec(
            "T",
            "adaptor",
            0,
            "success",
            stiffness_by_phase={
                "Contact": {
                    "mean": [100.0, 100.0, 50.0],
                    "min": [90.0, 90, 40],
                    "max": [110.0, 110, 60],
                    "samples": 30,
                },
                "Free_motion": {
                    "mean": [900.0, 900, 900],
                    "min": [900.0, 900, 900],
                    "max": [900.0, 900, 900],
                    "samples": 10,
                },
            },
        ),
        rec(
            "T",
            "adaptor",
            1,
            "success",
            stiffness_by_phase={
                "Contact": {
                    "mean": [200.0, 300.0, 50.0],
                    "min": [150.0, 80, 45],
                    "max": [250.0, 320, 55],
                    "samples": 10,
                },
                "Retreat": {
                    "mean": [500.0, 500, 500],
                    "min": [500.0, 500, 500],
                    "max": [500.0, 500, 500],
                    "samples": 0,
                },
            },
        ),
    ]
    (row,) = summarize(records)
    contact = row["stiffness_by_phase"]["Contact"]
    assert contact["mean"] == pytest.approx([125.0, 150.0, 50.0])  # (100*30 + 200*10) / 40, not 150
    assert contact["min"] == pytest.approx([90.0, 80.0, 40.0])
    assert contact["max"] == pytest.approx([250.0, 320.0, 60.0])
    assert contact["samples"] == 40
    assert row["stiffness_by_phase"]["Free_motion"]["samples"] == 10
    assert "Retreat" not in row["stiffness_by_phase"]  # no samples, no statistics


@pytest.mark.parametrize(("field", "value"), [("stage", "vic"), ("outcome", "crashed")])
def test_summary_rejects_unknown_labels(field: str, value: str) -> None:
    with pytest.raises(ValueError, match=field):
        summarize([{**rec("T", "baseline", 0, "success"), field: value}])


def test_summary_of_nothing_is_empty() -> None:
    assert summarize([]) == []
    assert paired_differences([]) == []


# ---------------------------------------------------------------------------------------------- paired


def test_paired_by_seed() -> None:
    base = ["success", "force_violation", "force_violation", "timeout", "success", "error"]
    adap = ["success", "success", "force_violation", "success", "timeout", "success"]
    records = [rec("T", "baseline", s, o) for s, o in enumerate(base)]
    records += [rec("T", "adaptor", s, o) for s, o in enumerate(adap)]
    records.append(rec("T", "adaptor", 99, "success"))  # no baseline for seed 99: not paired
    records.append(rec("T", "baseline", 98, "force_violation"))  # nor this one
    (d,) = paired_differences(records)
    assert d["n_pairs"] == 6 and d["unpaired_seeds"] == 2
    assert d["only_adaptor_succeeded"] == 3  # seeds 1, 3, 5
    assert d["only_baseline_succeeded"] == 1  # seed 4
    assert d["both_succeeded"] == 1 and d["neither_succeeded"] == 1
    assert d["baseline_success_rate"] == pytest.approx(2 / 6)
    assert d["adaptor_success_rate"] == pytest.approx(4 / 6)
    assert d["success_rate_diff"] == pytest.approx(2 / 6)
    assert d["force_violation_rate_diff"] == pytest.approx((1 - 2) / 6)
    assert d["mcnemar_p"] == pytest.approx(mcnemar_exact_p(3, 1))


def test_paired_pairs_by_seed_not_by_order() -> None:
    records = [
        rec("T", "baseline", 1, "success"),
        rec("T", "baseline", 2, "timeout"),
        rec("T", "adaptor", 2, "timeout"),
        rec("T", "adaptor", 1, "success"),
    ]
    (d,) = paired_differences(records)
    assert d["only_adaptor_succeeded"] == 0 and d["only_baseline_succeeded"] == 0
    assert d["success_rate_diff"] == 0.0


def test_paired_per_task_and_policy_and_without_pairs() -> None:
    records = [
        rec("A", "baseline", 0, "timeout"),
        rec("A", "adaptor", 0, "success"),
        rec("A", "baseline", 0, "success", policy="pi0"),
        rec("B", "baseline", 0, "success"),
    ]
    diffs = paired_differences(records)
    assert [(d["task"], d["policy"]) for d in diffs] == [("A", "scripted"), ("A", "pi0"), ("B", "scripted")]
    assert diffs[0]["success_rate_diff"] == 1.0
    assert diffs[1]["n_pairs"] == 0 and diffs[1]["success_rate_diff"] is None


def test_paired_rejects_duplicate_seed() -> None:
    records = [
        rec("T", "baseline", 0, "success"),
        rec("T", "baseline", 0, "timeout"),
        rec("T", "adaptor", 0, "success"),
    ]
    with pytest.raises(ValueError, match="seed 0"):
        paired_differences(records)


def test_mcnemar_exact() -> None:
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(5, 0) == pytest.approx(2 / 32)
    assert mcnemar_exact_p(3, 1) == pytest.approx(2 * 5 / 16)
    assert mcnemar_exact_p(2, 2) == 1.0
    assert math.isclose(mcnemar_exact_p(10, 2), mcnemar_exact_p(2, 10))


def test_task_failure_outcome_is_counted() -> None:
    (row,) = summarize([rec("R1", "adaptor", 0, "task_failure"), rec("R1", "adaptor", 1, "success")])
    assert row["task_failure_count"] == 1 and row["task_failure_rate"] == 0.5
    assert row["success_rate"] == 0.5
