"""``compliantvla bench``: the figures' shape and arithmetic (never their timings: that is the
benchmark's job, on an idle machine, docs/performance.md)."""

from __future__ import annotations

import json
import math

import pytest

from cli_run import run_cli
from compliantvla.bench import FIGURE_NAMES, Figure, format_table, run_bench

KEYS = {"name", "value", "unit", "baseline_value", "ratio", "target_ratio", "higher_is_better", "ok"}


def test_ratio_and_ok_follow_the_direction() -> None:
    lower = Figure("vic_tick", 10.0, "us", 40.0, "mj_step", 0.5, False)
    assert lower.ratio == 0.25 and lower.ok
    assert not Figure("vic_tick", 30.0, "us", 40.0, "mj_step", 0.5, False).ok
    higher = Figure("eval_workers", 1.8, "episodes/s", 1.0, "1 worker", 1.7, True)
    assert higher.ok and not Figure("eval_workers", 1.6, "episodes/s", 1.0, "1 worker", 1.7, True).ok
    missing = Figure("libero_env_steps", math.nan, "steps/s", math.nan, "", 0.9, True, note="not installed")
    assert not missing.ok and missing.as_json()["ratio"] is None and missing.as_json()["value"] is None
    assert "n/a" in format_table([missing]) and "not installed" in format_table([missing])


def test_bench_json_prints_every_asked_figure_with_its_baseline() -> None:
    res = run_cli("bench", "--json", "--quick", "--only", "vic_tick,vic_tick_p99,state_read,closed_loop")
    assert res.returncode == 0, res.stderr
    figs = json.loads(res.stdout)
    assert [f["name"] for f in figs] == ["vic_tick", "vic_tick_p99", "state_read", "closed_loop"]
    for f in figs:
        assert set(f) >= KEYS, f
        assert f["value"] > 0 and f["baseline_value"] > 0
        assert f["ratio"] == pytest.approx(f["value"] / f["baseline_value"])
        want = f["ratio"] >= f["target_ratio"] if f["higher_is_better"] else f["ratio"] <= f["target_ratio"]
        assert f["ok"] is want
    assert figs[0]["unit"] == "us" and figs[3]["unit"] == "ticks/s"


def test_bench_text_table_and_a_bad_figure_name() -> None:
    res = run_cli("bench", "--quick", "--only", "vic_tick")
    assert res.returncode == 0, res.stderr
    assert "vic_tick" in res.stdout and "reference tick (readable numpy)" in res.stdout
    bad = run_cli("bench", "--only", "vic_tick,warp_drive")
    assert bad.returncode != 0
    assert bad.stderr.strip().splitlines() == [
        f"compliantvla bench: --only warp_drive: unknown; expected any of {', '.join(FIGURE_NAMES)}"
    ]
    with pytest.raises(ValueError, match="unknown figure"):
        run_bench(only=["warp_drive"])


def test_tick_jitter_script_prints_the_tick_beside_fixed_work() -> None:
    import re
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("numba")
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "tick_jitter.py"
    cmd = [sys.executable, str(script), "--ticks", "300"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert [line.split()[0] for line in lines] == ["tick", "busy", "mj_step"]
    for line in lines:
        m = re.search(r"median +([\d.]+) us +p99 +([\d.]+) us +p99/median ([\d.]+)", line)
        assert m, line
        med, p99, ratio = map(float, m.groups())
        assert 0 < med <= p99 and ratio == pytest.approx(p99 / med, rel=0.01)  # printed to 0.1 us
