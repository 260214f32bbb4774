"""End to end on the real MuJoCo scenes: episodes, bad input, the CLI's files."""

import json

import numpy as np
import pytest

from compliantvla.cli import main
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.base import ActionChunk, PolicyError
from compliantvla.policies.scripted.registry import stand_in


class NaNPolicy:
    name = "nan-policy"

    def __init__(self, bad_after=3):
        self.bad_after = bad_after
        self.calls = 0

    def reset(self, seed):
        self.calls = 0

    def infer(self, obs):
        self.calls += 1
        a = np.zeros((10, 7))
        if self.calls > self.bad_after:
            a[2, 1] = np.nan
        return ActionChunk(a)


@pytest.fixture(scope="module")
def env():
    e = WipeBoard(render=False)
    yield e
    e.close()


def test_nan_action_ends_episode_as_error_with_reason(env):
    rec, _, _ = run_episode(env, NaNPolicy(), "adaptor", 0, None, ProtocolConfig(max_env_steps=40))
    assert rec["outcome"] == "error" and "non-finite action" in rec["reason"]
    assert rec["steps"] == 15  # three chunks of 5 steps ran before the bad one
    assert np.all(np.isfinite(env.data.ctrl))
    with pytest.raises(PolicyError):
        ActionChunk(np.zeros((4, 6)))


def test_stages_share_the_initial_state_and_record_both_verdicts(env):
    cfg = ProtocolConfig(max_env_steps=30)
    a, ta, _ = run_episode(env, stand_in("R2", 1.0), "baseline", 5, None, cfg)
    b, tb, _ = run_episode(env, stand_in("R2", 1.0), "adaptor", 5, None, cfg)
    assert np.allclose(ta["ee_pos_m"][0], tb["ee_pos_m"][0], atol=0.02)
    for rec in (a, b):
        assert {"force_violation_physics", "violation_samples_physics", "peak_force_n"} <= rec.keys()
        assert rec["policy"] == "scripted-R2(severity=1)"
    assert a["coach"] == "none" and b["coach"] == "offline-rules-v1"
    assert set(tb["phase"]) <= {"Free_motion", "Approaching", "Contact", "Retreat"}


def test_wiping_cleans_patches_only_in_contact(env):
    env.reset(0)
    assert env.cleaned_fraction() == 0.0
    rec, _, _ = run_episode(env, stand_in("R2", 0.0), "adaptor", 0, None, ProtocolConfig())
    assert rec["outcome"] == "success" and rec["task_metrics"]["cleaned_fraction"] >= 0.9


def test_cli_unknown_task_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", "--tasks", "R1,R9", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "unknown task(s) R9" in capsys.readouterr().err


def test_cli_eval_writes_results_and_plots(tmp_path, capsys):
    rc = main(
        [
            "eval",
            "--tasks",
            "R2",
            "--episodes",
            "2",
            "--seed",
            "3",
            "--max-steps",
            "40",
            "--workers",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())
    eps = res["episodes"]
    assert [(e["seed"], e["stage"]) for e in eps] == [
        (3, "baseline"),
        (3, "adaptor"),
        (4, "baseline"),
        (4, "adaptor"),
    ]
    for e in eps:
        assert e["outcome"] in {"success", "force_violation", "timeout", "error", "task_failure"}
        assert len(e["peak_force_n"]) == 3 and e["steps"] <= 40
    assert {r["stage"] for r in res["summary"]} == {"baseline", "adaptor"}
    assert (tmp_path / "results.csv").exists()
    assert (tmp_path / "plots" / "R2_force_stiffness.png").stat().st_size > 10_000
    assert "R2" in capsys.readouterr().out


def test_cli_run_saves_series_and_camera_frames(tmp_path):
    rc = main(
        [
            "run",
            "--task",
            "R2",
            "--stage",
            "adaptor",
            "--seed",
            "0",
            "--max-steps",
            "25",
            "--frames-every",
            "10",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    with np.load(tmp_path / "trace.npz") as z:
        assert z["wrench_n"].shape == (25, 6) and z["stiffness_n_per_m"].shape == (25, 3)
        assert set(z["phase"]) <= {"Free_motion", "Approaching", "Contact", "Retreat"}
    with np.load(tmp_path / "frames.npz") as f:
        assert f["wrist"].shape == (3, 224, 224, 3) and f["overview"].shape == (3, 224, 224, 3)
        assert f["overview"].std() > 5  # a real picture, not a blank buffer
    assert json.loads((tmp_path / "episode.json").read_text())["episode"]["task"] == "R2"
    assert (tmp_path / "force_stiffness.png").exists()


def test_cli_coach_offline_json(capsys):
    rc = main(
        [
            "coach",
            "--backend",
            "offline",
            "--instruction",
            "wipe the whiteboard",
            "--force",
            "0,0,-8",
            "--motion",
            "0.01,0,0",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["phase"] == "Contact" and len(out["stiffness_n_per_m"]) == 3 and out["latency_s"] >= 0


def test_cli_eval_severity_sweep_writes_a_robustness_curve(tmp_path):
    rc = main(
        [
            "eval",
            "--tasks",
            "R2",
            "--episodes",
            "1",
            "--severity",
            "0,1",
            "--max-steps",
            "30",
            "--workers",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert sorted({e["severity"] for e in res["episodes"]}) == [0.0, 1.0]
    assert {r["policy"] for r in res["summary"]} == {"scripted-R2(severity=0)", "scripted-R2(severity=1)"}
    assert (tmp_path / "plots" / "robustness.png").stat().st_size > 10_000
    assert (tmp_path / "severity_1" / "traces" / "R2_adaptor_0.npz").exists()
    assert main(["run", "--task", "R2", "--severity", "0,1", "--out", str(tmp_path / "run")]) == 2


def test_realtime_pacing_keeps_episode_time_at_wall_time(env):
    cfg = ProtocolConfig(max_env_steps=12, realtime=True)
    rec, _, _ = run_episode(env, stand_in("R2", 0.0), "baseline", 0, None, cfg)
    assert rec["steps"] == 12
    # 12 steps of 50 ms: the last step starts no earlier than 0.55 s after the first
    assert rec["wall_s"] >= 0.55
    fast, _, _ = run_episode(env, stand_in("R2", 0.0), "baseline", 0, None, ProtocolConfig(max_env_steps=12))
    assert fast["wall_s"] < rec["wall_s"]
