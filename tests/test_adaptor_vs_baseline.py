"""Slow guards of issue 10's measured numbers on a few held-out seeds (docs/RESULTS.md, seeds
100-119): the adaptor's success and both force verdicts against the baseline's, per backend."""

from __future__ import annotations

import pytest

from compliantvla.coach.factory import build_coach
from compliantvla.evaluation.protocol import run_episode
from compliantvla.evaluation.runner import make_env
from compliantvla.policies.scripted.registry import stand_in


def _both_stages(task_id: str, seeds: range, severity: float) -> dict[str, list[dict]]:
    env = make_env(task_id)
    try:
        out: dict[str, list[dict]] = {"baseline": [], "adaptor": []}
        for stage in out:
            for seed in seeds:
                coach = build_coach("offline", task_id, seed) if stage == "adaptor" else None
                out[stage].append(run_episode(env, stand_in(task_id, severity), stage, seed, coach)[0])
        return out
    finally:
        env.close()


def _count(records: list[dict], key: str, value=True) -> int:
    return sum(r[key] == value for r in records)


@pytest.mark.slow
@pytest.mark.parametrize("task_id", ["R1", "R2"])
def test_mujoco_adaptor_succeeds_where_the_baseline_breaks(task_id: str) -> None:
    """Severity 1, seeds 100-103 (measured with the steered R1 push and this arm's reference mass:
    R1 baseline 2/4 success, 2 force violations, 4/4 tripping 1 kHz; adaptor 4/4, 0, 4/4. R2
    baseline 0/4, 4 force violations, 4/4; adaptor 4/4, 0, 4/4)."""
    rec = _both_stages(task_id, range(100, 104), 1.0)
    base, ada = rec["baseline"], rec["adaptor"]
    assert _count(ada, "outcome", "success") == 4, [r["outcome"] for r in ada]
    assert _count(ada, "outcome", "force_violation") == 0
    assert _count(base, "outcome", "success") <= 2
    assert _count(ada, "force_violation_physics") <= _count(base, "force_violation_physics")


@pytest.mark.slow
def test_libero_t4_adaptor_matches_the_baseline_clean() -> None:
    """T4 clean, seeds 100-102 (measured: baseline 2/3, adaptor 3/3 in fewer steps)."""
    pytest.importorskip("libero.libero")
    rec = _both_stages("T4", range(100, 103), 0.0)
    base, ada = rec["baseline"], rec["adaptor"]
    assert _count(ada, "outcome", "success") >= _count(base, "outcome", "success")
    assert _count(ada, "outcome", "success") == 3
    assert _count(ada, "outcome", "force_violation") == 0
