"""``eval --ray-address``: the same job on a local Ray cluster gives the process pool's results.

A Ray head (``ray start --head --block``, 2 CPUs, its own temp folder, a free port) runs for this
module. R1 and R2, 2 seeds, both stages, 30 env steps: the records (timings aside), the journal's
episode set and every trace sample equal ``--workers 2``'s; a run cut to 3 journalled episodes and
resumed on Ray ends with the uninterrupted episode set; each actor keeps its env (at most one build
per actor and task, where one per episode would be 8). Without Ray, ``--ray-address`` is one line.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("ray")

from cli_run import run_cli
from compliantvla.evaluation.journal import JOURNAL_FILE, EpisodeJournal, read_journal
from compliantvla.evaluation.plots import load_trace
from compliantvla.evaluation.protocol import ProtocolConfig
from compliantvla.evaluation.runner import TIMING_KEYS, EvalConfig, run_eval

ENV = {"OPENBLAS_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
JOB = ["--tasks", "R1,R2", "--episodes", "2", "--seed", "3", "--max-steps", "30", "--no-plots"]
RAY_CPUS = 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    """A local Ray head for this module (stopped, with every process it started, at the end)."""
    ray_exe = Path(sys.executable).with_name("ray")
    if not ray_exe.exists():
        pytest.skip("no ray executable beside this Python")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must stay < 108 chars
    head = subprocess.Popen(
        [
            str(ray_exe), "start", "--head", "--block", "--port", str(port), "--temp-dir", temp,
            "--num-cpus", str(RAY_CPUS), "--include-dashboard=false", "--disable-usage-stats",
            "--object-store-memory", str(200 * 1024**2),
        ],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, **ENV},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while True:  # the GCS listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and head.poll() is None, "ray start --head failed"
                time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGTERM)  # `ray start --block` stops what it started on SIGTERM
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
        shutil.rmtree(temp, ignore_errors=True)


def _comparable(records: list[dict]) -> dict[tuple, dict]:
    out = {}
    for rec in records:
        r = {k: v for k, v in rec.items() if k not in TIMING_KEYS}
        r["advice"] = [  # the advice itself (not its latency) must match too
            (a.get("time_s"), a.get("phase"), a.get("stiffness_n_per_m")) for a in rec.get("advice_log") or []
        ]
        out[(rec["task"], rec["stage"], rec["seed"])] = r
    return out


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The job on the process pool (2 workers)."""
    out = tmp_path_factory.mktemp("pool")
    res = run_cli("eval", *JOB, "--workers", "2", "--out", str(out), env=ENV, timeout=600)
    assert res.returncode == 0, res.stderr
    return out


@pytest.mark.slow
def test_ray_gives_the_process_pools_results(ray_address: str, pool_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "ray"
    res = run_cli("eval", *JOB, "--ray-address", ray_address, "--out", str(out), env=ENV, timeout=600)
    assert res.returncode == 0, res.stderr
    pool = json.loads((pool_run / "results.json").read_text())
    ray = json.loads((out / "results.json").read_text())
    assert len(ray["episodes"]) == len(pool["episodes"]) == 8
    assert _comparable(ray["episodes"]) == _comparable(pool["episodes"])
    assert ray["meta"]["ray_address"] == ray_address
    # the journal was written by the same code: the same episode keys, each once
    ray_keys = [k for k, _ in read_journal(out / JOURNAL_FILE).entries]
    pool_keys = [k for k, _ in read_journal(pool_run / JOURNAL_FILE).entries]
    assert len(ray_keys) == 8 and sorted(ray_keys) == sorted(pool_keys)
    # the traces came back from the actors, sample for sample the pool's
    names = sorted(p.name for p in (pool_run / "traces").glob("*.npz"))
    assert len(names) == 8 and names == sorted(p.name for p in (out / "traces").glob("*.npz"))
    for name in names:
        a, b = load_trace(pool_run / "traces" / name), load_trace(out / "traces" / name)
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}: {key}")
    assert not list(out.glob("**/.*.tmp"))  # every file renamed into place
    progress = [line for line in res.stderr.splitlines() if line.startswith("eval ")]
    assert progress[0].startswith("eval 0/8") and progress[-1].startswith("eval 8/8 (100%)"), res.stderr
    assert all("ETA" in line for line in progress)


@pytest.mark.slow
def test_resume_on_ray_keeps_envs_and_ends_with_the_full_set(
    ray_address: str, pool_run: Path, tmp_path: Path
) -> None:
    # a run cut short after 3 episodes: its journal holds the header and 3 episode lines
    out = tmp_path / "resumed"
    out.mkdir()
    lines = (pool_run / JOURNAL_FILE).read_bytes().split(b"\n")
    (out / JOURNAL_FILE).write_bytes(b"\n".join(lines[:4]) + b"\n")
    header = read_journal(out / JOURNAL_FILE).header
    assert header is not None
    cfg = EvalConfig(
        tasks=("R1", "R2"),
        episodes=2,
        seed=3,
        workers=0,  # one actor per cluster CPU
        protocol=ProtocolConfig(max_env_steps=30),
        ray_address=ray_address,
    )
    stats: dict = {}
    with EpisodeJournal.resume(out / JOURNAL_FILE, header["config"], header["meta"]) as journal:
        assert len(journal.done) == 3
        ran = run_eval(cfg, out, journal=journal, stats=stats)
        assert len(ran) == 5  # only the missing ones ran
        final = journal.records
    pool = read_journal(pool_run / JOURNAL_FILE)
    assert _comparable(final) == _comparable(pool.records)
    # 2 actors, 2 tasks: at most one env per actor and task (one per episode would be 5)
    assert 2 <= stats["env_builds"] <= 2 * RAY_CPUS
    again = run_eval(replace(cfg, ray_address=ray_address), out / "second", stats=stats)
    assert len(again) == 8  # a second connection from the same process works too


def test_ray_address_without_ray_is_one_line(tmp_path: Path) -> None:
    argv = ["eval", "--tasks", "R2", "--episodes", "1", "--ray-address", "auto", "--out", str(tmp_path)]
    res = run_cli(*argv, timeout=60, without=["ray"])
    assert res.returncode == 1
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "[ray]" in res.stderr and "--ray-address" in res.stderr
    assert not (tmp_path / JOURNAL_FILE).exists()  # refused before anything ran


def test_ray_address_with_nothing_listening_is_one_line(tmp_path: Path) -> None:
    port = _free_port()  # closed again: nothing listens there
    res = run_cli(
        "eval", "--tasks", "R2", "--episodes", "1", "--ray-address", f"127.0.0.1:{port}", "--out",
        str(tmp_path), env=ENV, timeout=60,
    )  # fmt: skip
    assert res.returncode == 1
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert f"127.0.0.1:{port}" in res.stderr and "ray start --head" in res.stderr
