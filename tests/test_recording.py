"""What an episode records (issue 13, item 4) and ``--record video`` (item 5, part).

From the files alone (the trace, its ``episode_config_json``, the ``--tick-log`` file) a reader
recomputes both force verdicts with its own implementation of the rule (3 consecutive samples
with some |F_i| over the limit) and gets the record's; the tick log holds steps x ticks per step
rows. A short R2 baseline episode trips both verdicts (seed 0 presses 100 N into the board by
env step ~43); a short adaptor episode trips neither. ``run --record video`` writes an mp4 that
OpenCV opens with one frame per env step, both cameras side by side, not blank.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from cli_run import run_cli
from compliantvla.evaluation.plots import load_trace, plot_trace
from compliantvla.evaluation.protocol import ProtocolConfig
from compliantvla.evaluation.runner import EvalConfig, run_eval, tick_log_path

TRACE_KEYS_NEW = ("action", "joint_pos_rad", "joint_torque_nm", "episode_config_json")
ADAPTOR_INTERNALS = (
    "coach_stiffness_n_per_m",
    "filtered_stiffness_n_per_m",
    "rot_stiffness_nm_per_rad",
    "rot_damping_nms_per_rad",
    "effective_mass_kg",
    "tank_energy_j",
)


def verdict(forces_n: np.ndarray, limit_n: float, consecutive: int) -> tuple[bool, int]:
    """The force rule, written afresh: (tripped, violation samples) over (n, >=3) samples.
    A non-finite sample is no violation and breaks a run (as safety.ForceMonitor)."""
    f = np.abs(np.asarray(forces_n, dtype=np.float64)[:, :3])
    finite = np.isfinite(f).all(axis=1)
    over = finite & (f > limit_n).any(axis=1)
    run = longest = 0
    for v in over:
        run = run + 1 if v else 0
        longest = max(longest, run)
    return longest >= consecutive, int(over.sum())


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict]]:
    """R2 seed 0, both stages, 45 env steps at most, with the tick log: (out folder, records)."""
    out = tmp_path_factory.mktemp("rec")
    cfg = EvalConfig(
        tasks=("R2",),
        episodes=1,
        seed=0,
        workers=1,
        protocol=ProtocolConfig(max_env_steps=45),
        tick_log=True,
    )
    records = run_eval(cfg, out)
    return out, {r["stage"]: r for r in records}


@pytest.mark.parametrize("stage", ["baseline", "adaptor"])
def test_files_recompute_both_verdicts(recorded: tuple[Path, dict], stage: str) -> None:
    out, records = recorded
    rec = records[stage]
    trace_path = out / "traces" / f"R2_{stage}_0.npz"
    trace = load_trace(trace_path)
    conf = json.loads(str(trace["episode_config_json"]))
    limit_n = conf["protocol"]["force_limit_n"]
    consecutive = conf["protocol"]["consecutive_violations"]
    assert (limit_n, consecutive) == (30.0, 3)

    # env rate: the trace's wrench rows are the samples the env-rate monitor judged
    tripped, samples = verdict(trace["wrench_n"], limit_n, consecutive)
    assert (tripped, samples) == (rec["force_violation_env"], rec["violation_samples"])
    np.testing.assert_allclose(np.abs(trace["wrench_n"][:, :3]).max(0), rec["peak_force_n"])

    # physics rate (1 kHz): the tick log, float32
    ticks = np.load(tick_log_path(trace_path))
    n_steps, per_step = rec["steps"], int(ticks["ticks_per_step"])
    assert per_step == conf["ticks_per_step"] == 50
    for key, width in (("wrench_n", 6), ("alpha", 3), ("stiffness_n_per_m", 3)):
        assert ticks[key].shape == (n_steps * per_step, width)
        assert ticks[key].dtype == np.float32
    tripped, samples = verdict(ticks["wrench_n"], limit_n, consecutive)
    assert (tripped, samples) == (rec["force_violation_physics"], rec["violation_samples_physics"])
    peak_physics_n = np.abs(ticks["wrench_n"][:, :3]).max(0)
    np.testing.assert_allclose(peak_physics_n, rec["peak_force_physics_n"], rtol=1e-6)
    if stage == "baseline":  # the short episode is a real test: seed 0 presses through the limit
        assert rec["outcome"] == "force_violation" and rec["force_violation_physics"]
    else:
        assert not rec["force_violation_env"] and not rec["force_violation_physics"]

    # the env-rate K is the last tick's K of each step (the adaptor's k_final; the baseline's gains)
    k_last_tick = ticks["stiffness_n_per_m"][per_step - 1 :: per_step]
    np.testing.assert_allclose(k_last_tick, trace["stiffness_n_per_m"], rtol=1e-6)
    if stage == "adaptor":
        assert conf["adaptor"]["force_limit_n"] == limit_n
        assert (ticks["alpha"] <= 1).all() and (ticks["alpha"] > 0).all()
        np.testing.assert_allclose(ticks["alpha"][per_step - 1 :: per_step], trace["alpha"], rtol=1e-6)
    else:
        assert conf["baseline_gains"]["stiffness_n_per_m"] == 2000.0
        assert (ticks["stiffness_n_per_m"] == 2000.0).all()


@pytest.mark.parametrize("stage", ["baseline", "adaptor"])
def test_trace_holds_actions_joints_torques(recorded: tuple[Path, dict], stage: str) -> None:
    out, records = recorded
    trace = load_trace(out / "traces" / f"R2_{stage}_0.npz")
    n = records[stage]["steps"]
    for key in TRACE_KEYS_NEW + ADAPTOR_INTERNALS:
        assert key in trace, key
    assert trace["action"].shape == trace["joint_pos_rad"].shape == trace["joint_torque_nm"].shape == (n, 7)
    assert np.isfinite(trace["joint_torque_nm"]).all()  # both stages on MuJoCo expose the torques
    assert np.abs(trace["joint_torque_nm"]).max() > 1.0  # the arm is held against gravity
    assert np.ptp(trace["joint_pos_rad"], axis=0).max() > 1e-3  # the arm moved
    assert set(np.unique(trace["action"][:, 6])) <= {-1.0, 1.0}  # the gripper entry as commanded
    conf = json.loads(str(trace["episode_config_json"]))
    source = conf["joint_torque_source"]
    assert ("data.ctrl" in source) if stage == "baseline" else ("VIC" in source)
    if stage == "adaptor":
        assert (trace["tank_energy_j"] > 0).any() and (trace["effective_mass_kg"][:, :3] > 0).all()
    plot_trace(trace, out / f"{stage}.png", stage)  # the existing reader takes the new file


def _run_cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {"OPENBLAS_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return run_cli(*args, env=env, timeout=timeout)


def test_run_record_video_and_tick_log(tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    steps = 30
    res = _run_cli(
        "run", "--task", "R2", "--seed", "0", "--max-steps", str(steps), "--frames-every", "0",
        "--tick-log", "--record", "video", "--out", str(tmp_path),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    episode = json.loads((tmp_path / "episode.json").read_text())
    assert episode["meta"]["tick_log"] is True and episode["meta"]["record"] == ["video"]
    assert episode["episode"]["steps"] == steps
    ticks = np.load(tmp_path / "ticks.npz")
    assert ticks["wrench_n"].shape == (steps * 50, 6)

    cap = cv2.VideoCapture(str(tmp_path / "episode.mp4"))
    assert cap.isOpened()
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(20.0)
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert len(frames) == steps
    h, w = frames[0].shape[:2]
    assert (w, h) == (2 * 224, 224 + 56)  # wrist | overview over the overlay band
    for frame in (frames[0], frames[-1]):
        for cam in (frame[:224, :224], frame[:224, 224:]):  # each camera shows a scene, not a blank
            assert cam.std() > 10.0
        assert frame[224:].max() > 200  # the overlay's text is drawn
    assert not list(tmp_path.glob(".*.tmp.mp4"))  # renamed into place


def test_record_errors_are_one_line(tmp_path: Path) -> None:
    res = _run_cli("run", "--task", "R2", "--record", "gif", "--out", str(tmp_path), timeout=60)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "--record" in res.stderr and "video" in res.stderr and "rerun" in res.stderr


def test_record_video_without_opencv_is_one_line(tmp_path: Path) -> None:
    argv = ["run", "--task", "R2", "--max-steps", "2", "--record", "video", "--out", str(tmp_path)]
    res = run_cli(*argv, timeout=60, without=["cv2"])
    assert res.returncode == 1
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "[video]" in res.stderr
    assert not (tmp_path / "episode.mp4").exists()


def test_eval_writes_videos_and_tick_logs(tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    res = _run_cli(
        "eval", "--tasks", "R2", "--episodes", "1", "--max-steps", "10", "--workers", "1", "--no-plots",
        "--tick-log", "--record", "video", "--video-every", "2", "--out", str(tmp_path),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert (meta["tick_log"], meta["record"], meta["video_every_steps"]) == (True, ["video"], 2)
    for stage in ("baseline", "adaptor"):
        assert np.load(tmp_path / "traces" / f"R2_{stage}_0.ticks.npz")["wrench_n"].shape == (10 * 50, 6)
        cap = cv2.VideoCapture(str(tmp_path / "videos" / f"R2_{stage}_0.mp4"))
        assert cap.isOpened() and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)  # episode time kept
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5  # steps 0, 2, 4, 6, 8
        cap.release()
