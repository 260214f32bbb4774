"""--workers N: one env per worker for all its episodes, the same records as one worker, and the
progress line with its ETA on stderr."""

from __future__ import annotations

import io
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from compliantvla.evaluation.plots import load_trace
from compliantvla.evaluation.progress import ProgressLine, format_duration
from compliantvla.evaluation.protocol import ProtocolConfig
from compliantvla.evaluation.runner import TIMING_KEYS, EvalConfig, run_eval


def _comparable(records: list[dict]) -> list[dict]:
    out = []
    for rec in records:
        r = {k: v for k, v in rec.items() if k not in TIMING_KEYS}
        # the advice itself (not its latency) must match too
        r["advice"] = [
            (a.get("time_s"), a.get("phase"), a.get("stiffness_n_per_m")) for a in rec.get("advice_log", [])
        ]
        out.append(r)
    return out


def test_two_workers_keep_their_envs_and_match_one_worker(tmp_path: Path) -> None:
    cfg = EvalConfig(
        tasks=("R1", "R2"), episodes=3, seed=20, workers=1, protocol=ProtocolConfig(max_env_steps=40)
    )
    one: dict = {}
    two: dict = {}
    serial = run_eval(cfg, tmp_path / "w1", stats=one)
    pooled = run_eval(replace(cfg, workers=2), tmp_path / "w2", stats=two)
    assert len(serial) == len(pooled) == 12
    assert _comparable(pooled) == _comparable(serial)
    # one env per process and task: 2 sequentially; at most 2 per worker (R1, then R2) in the pool,
    # where rebuilding per episode (the old pool) made 12
    assert one["env_builds"] == 2
    assert 2 <= two["env_builds"] <= 4
    names = sorted(p.name for p in (tmp_path / "w1" / "traces").glob("*.npz"))
    assert len(names) == 12 and names == sorted(p.name for p in (tmp_path / "w2" / "traces").glob("*.npz"))
    for name in names:  # the time series too, sample for sample
        a, b = (load_trace(tmp_path / sub / "traces" / name) for sub in ("w1", "w2"))
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}: {key}")


def test_progress_line_counts_rate_and_eta() -> None:
    now = [100.0]
    out = io.StringIO()
    prog = ProgressLine(total=10, resumed=4, stream=out, log_interval_s=0.0, clock=lambda: now[0])
    prog.start()
    now[0] += 6.0
    prog.update({"task": "R2", "stage": "adaptor", "seed": 3, "outcome": "success"})
    now[0] += 6.0
    prog.update({"task": "R2", "stage": "baseline", "seed": 4, "outcome": "timeout"})
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("eval 4/10 (40%), 4 resumed") and "ETA --:--" in lines[0]
    # 2 episodes run in 12 s: 6 s each, 4 left -> 24 s
    assert lines[-1] == (
        "eval 6/10 (60%), 4 resumed | elapsed 0:12 | 6.0 s/episode | ETA 0:24 | R2 baseline seed 4: timeout"
    )
    assert format_duration(3725) == "1:02:05"


def test_progress_line_without_a_terminal_is_throttled_but_ends_complete() -> None:
    now = [0.0]
    out = io.StringIO()
    prog = ProgressLine(total=5, stream=out, log_interval_s=10.0, clock=lambda: now[0])
    prog.start()
    for _ in range(5):
        now[0] += 1.0
        prog.update(None)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[-1].startswith("eval 5/5 (100%)")


def test_eval_prints_progress_with_eta_on_stderr(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable, "-m", "compliantvla.cli", "eval", "--tasks", "R2", "--episodes", "2",
            "--max-steps", "10", "--workers", "2", "--no-plots", "--out", str(tmp_path),
        ],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    progress = [line for line in proc.stderr.splitlines() if line.startswith("eval ")]
    assert progress[0].startswith("eval 0/4") and progress[-1].startswith("eval 4/4 (100%)")
    assert all("ETA" in line for line in progress)
    assert "eval 4/4" not in proc.stdout  # stdout keeps the table only
