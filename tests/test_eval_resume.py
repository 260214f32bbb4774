"""Durable, resumable runs: episodes.jsonl written as episodes finish, SIGKILL + --resume, torn lines.

The scene is R2 (fast MuJoCo) with few env steps so a whole test takes seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from compliantvla.cli import main
from compliantvla.evaluation.journal import (
    JOURNAL_FILE,
    EpisodeJournal,
    EpisodeKey,
    read_journal,
)

# 4 seeds x 2 stages = 8 episodes of <= 60 env steps (~0.4 s each on the 2-core box)
ARGS = ["eval", "--tasks", "R2", "--episodes", "4", "--seed", "10", "--max-steps", "60", "--no-plots"]
# what an episode's outcome is judged by; timings (wall_s, rates) legitimately differ between runs
OUTCOME_KEYS = (
    "outcome",
    "reason",
    "steps",
    "peak_force_n",
    "peak_force_physics_n",
    "violation_samples",
    "force_violation_env",
    "force_violation_physics",
    "stiffness_by_phase",
    "task_metrics",
)


def _episode_lines(path: Path) -> list[dict]:
    """The journal's complete episode lines (its header and a torn tail left out)."""
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")[1:-1]  # drop the header and whatever follows the last \n
    return [json.loads(line) for line in lines]


def _outcomes(records: list[dict]) -> dict[tuple, dict]:
    return {(r["task"], r["stage"], r["seed"]): {k: r.get(k) for k in OUTCOME_KEYS} for r in records}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """An uninterrupted run's results.json (one worker)."""
    out = tmp_path_factory.mktemp("uninterrupted")
    assert main([*ARGS, "--workers", "1", "--out", str(out)]) == 0
    return json.loads((out / "results.json").read_text())


def test_sigkill_mid_run_then_resume_gives_the_uninterrupted_episode_set(
    tmp_path: Path, reference: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    journal = out / JOURNAL_FILE
    proc = subprocess.Popen(
        [sys.executable, "-m", "compliantvla.cli", *ARGS, "--workers", "2", "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and len(_episode_lines(journal)) < 2 and proc.poll() is None:
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = _episode_lines(journal)
    assert 2 <= len(before) < 8, f"the kill did not land mid-run ({len(before)} of 8 episodes written)"
    assert not (out / "results.json").exists()  # the run never got to its end
    time.sleep(0.5)  # the orphaned workers see their parent gone and exit (runner._exit_with_parent)

    assert main([*ARGS, "--workers", "2", "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert f"{len(before)} resumed" in err and "ETA" in err

    after = _episode_lines(journal)
    keys = [EpisodeKey.from_dict(e["key"]) for e in after]
    assert len(keys) == len(set(keys)) == 8  # every episode exactly once: none lost, none run twice
    assert after[: len(before)] == before  # what was on disk at the kill is kept as it was
    res = json.loads((out / "results.json").read_text())
    assert res["meta"]["resumed_episodes"] == len(before)
    ref = reference["episodes"]
    assert [(r["task"], r["stage"], r["seed"]) for r in res["episodes"]] == [
        (r["task"], r["stage"], r["seed"]) for r in ref
    ]
    assert _outcomes(res["episodes"]) == _outcomes(ref)
    # traces of every episode, each a complete npz (written via a rename, never half-written)
    from compliantvla.evaluation.plots import load_trace

    for r in res["episodes"]:
        assert len(load_trace(out / "traces" / f"{r['task']}_{r['stage']}_{r['seed']}.npz")["time_s"])


def _torn_run(tmp_path: Path, reference_dir: Path | None = None) -> tuple[Path, int]:
    """A finished two-episode run whose journal then loses the end of its last line (and its
    results.json): what a crash in the middle of the last append leaves."""
    out = tmp_path / "torn"
    argv = ["eval", "--tasks", "R2", "--episodes", "1", "--seed", "3", "--max-steps", "30"]
    assert main([*argv, "--workers", "1", "--no-plots", "--out", str(out)]) == 0
    path = out / JOURNAL_FILE
    data = path.read_bytes()
    last_start = data.rstrip(b"\n").rfind(b"\n") + 1
    path.write_bytes(data[: last_start + (len(data) - last_start) // 2])  # half of the last line
    (out / "results.json").unlink()
    return out, len(data) - last_start


def test_torn_last_line_is_reported_skipped_and_rerun_on_resume(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = _torn_run(tmp_path)
    contents = read_journal(out / JOURNAL_FILE)
    assert contents.torn is not None and contents.torn.line_number == 3
    assert [(k.stage, k.seed) for k, _ in contents.entries] == [("baseline", 3)]
    capsys.readouterr()

    # the report derives results.json from the intact lines and says so in one line
    assert main(["report", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "line 3" in err[0] and "torn" in err[0], err
    assert [e["stage"] for e in json.loads((out / "results.json").read_text())["episodes"]] == ["baseline"]
    assert (out / "report.html").exists()

    argv = ["eval", "--tasks", "R2", "--episodes", "1", "--seed", "3", "--max-steps", "30"]
    assert main([*argv, "--workers", "1", "--no-plots", "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert err.count("is torn") == 1 and "1 resumed" in err
    lines = (out / JOURNAL_FILE).read_bytes().split(b"\n")
    assert lines[-1] == b"" and len(lines) == 4  # header, 2 episodes, the final newline
    assert [json.loads(line)["key"]["stage"] for line in lines[1:3]] == ["baseline", "adaptor"]
    assert read_journal(out / JOURNAL_FILE).torn is None
    res = json.loads((out / "results.json").read_text())
    assert [(e["stage"], e["seed"]) for e in res["episodes"]] == [("baseline", 3), ("adaptor", 3)]


def test_broken_line_before_the_last_is_an_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / JOURNAL_FILE
    j = EpisodeJournal.start(path, {"protocol": {}}, {})
    key = EpisodeKey("R2", "baseline", "scripted", "none", 1.0, 0)
    j.append(key, {"task": "R2", "stage": "baseline", "seed": 0, "outcome": "success", "policy": "p"})
    j.append(key.__class__("R2", "adaptor", "scripted", "offline", 1.0, 0), {"task": "R2"})
    j.close()
    lines = path.read_bytes().split(b"\n")
    lines[1] = lines[1][:10]  # damage in the middle of the file is not a crash artefact
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(ValueError, match="line 2"):
        read_journal(path)


def test_torn_header_and_empty_file_start_afresh(tmp_path: Path) -> None:
    path = tmp_path / JOURNAL_FILE
    for content in (b"", b'{"journal": "compliantvla-epi'):
        path.write_bytes(content)
        j = EpisodeJournal.resume(path, {"a": 1}, {}, warn=lambda _m: None)
        j.close()
        contents = read_journal(path)
        assert contents.header is not None and contents.header["config"] == {"a": 1}
        assert contents.entries == [] and contents.torn is None


def test_resume_with_other_knobs_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = _torn_run(tmp_path)
    capsys.readouterr()
    argv = ["eval", "--tasks", "R2", "--episodes", "1", "--seed", "3", "--max-steps", "31", "--no-plots"]
    assert main([*argv, "--workers", "1", "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2, err  # the torn line's note, then the refusal
    assert "protocol.max_env_steps" in err[-1] and "Traceback" not in err[-1]


def test_a_fresh_run_replaces_an_old_journal(tmp_path: Path) -> None:
    out, _ = _torn_run(tmp_path)
    argv = ["eval", "--tasks", "R2", "--episodes", "1", "--seed", "5", "--max-steps", "10", "--no-plots"]
    assert main([*argv, "--workers", "1", "--out", str(out)]) == 0
    contents = read_journal(out / JOURNAL_FILE)
    assert contents.torn is None and sorted({k.seed for k, _ in contents.entries}) == [5]


def test_resume_with_more_episodes_runs_only_the_new_seeds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "grow"
    argv = ["eval", "--tasks", "R2", "--seed", "3", "--max-steps", "10", "--no-plots", "--workers", "1"]
    assert main([*argv, "--episodes", "1", "--out", str(out)]) == 0
    first = read_journal(out / JOURNAL_FILE).entries
    capsys.readouterr()
    assert main([*argv, "--episodes", "2", "--out", str(out), "--resume"]) == 0
    assert "eval 4/4 (100%), 2 resumed" in capsys.readouterr().err
    entries = read_journal(out / JOURNAL_FILE).entries
    assert entries[:2] == first and [(k.stage, k.seed) for k, _ in entries[2:]] == [
        ("baseline", 4),
        ("adaptor", 4),
    ]
    res = json.loads((out / "results.json").read_text())
    assert [(e["seed"], e["stage"]) for e in res["episodes"]] == [
        (3, "baseline"), (3, "adaptor"), (4, "baseline"), (4, "adaptor")
    ]  # fmt: skip
