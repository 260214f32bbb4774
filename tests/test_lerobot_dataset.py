"""LeRobot-format datasets (issue 13 item 5, issue 14 item 7): ``eval --record lerobot`` and
``compliantvla record`` write a dataset that lerobot's own ``LeRobotDataset`` loads from a local
folder (no hub: ``HF_HUB_OFFLINE=1``), with the episode count, fps and feature shapes we declare,
and frames that are the episodes' traces: frame k's wrench, K, D, phase and state are the trace's
row k (after env step k), its action the row executed at step k+1; the images are the env's
renders (two cameras, 224 x 224, not blank, the same as the episode's bundle). Without lerobot,
both commands say in one line which extra to install.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
os.environ["HF_HUB_OFFLINE"] = "1"  # everything local: a hub lookup would fail here, not hang

from cli_run import ROOT, run_cli
from compliantvla.envs.mujoco.r1_push import PushBox
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.lerobot_dataset import (
    DATASET_DIR,
    EPISODES_META,
    STATE_NAMES,
    bundle_path,
    load_bundle,
)
from compliantvla.evaluation.plots import load_trace

STEPS = 24  # env steps per episode: 23 frames each
ENV = {"OPENBLAS_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}


def _load(root: Path):
    from compliantvla.evaluation.lerobot_dataset import import_lerobot

    LeRobotDataset = import_lerobot()
    return LeRobotDataset("compliantvla/episodes", root=root)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``eval --record lerobot`` on R1, seed 0, both stages, STEPS env steps."""
    pytest.importorskip("lerobot")
    out = tmp_path_factory.mktemp("eval_lerobot")
    res = run_cli(
        "eval", "--tasks", "R1", "--episodes", "1", "--seed", "0", "--max-steps", str(STEPS),
        "--workers", "1", "--no-plots", "--record", "lerobot", "--out", str(out),
        env=ENV, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert f"lerobot: {out / DATASET_DIR} (2 episodes, {2 * (STEPS - 1)} frames" in res.stdout
    return out


def test_eval_dataset_loads_with_lerobot(evaluated: Path) -> None:
    ds = _load(evaluated / DATASET_DIR)
    assert ds.num_episodes == 2 and ds.num_frames == 2 * (STEPS - 1)
    assert ds.fps == 20 and ds.meta.robot_type == "franka_fr3"
    shapes = {k: tuple(v["shape"]) for k, v in ds.features.items()}
    assert shapes["observation.images.wrist"] == shapes["observation.images.overview"] == (224, 224, 3)
    assert shapes["observation.state"] == (len(STATE_NAMES),) == (14,)
    assert shapes["observation.wrench"] == (6,) and shapes["action"] == (7,)
    assert shapes["observation.stiffness"] == shapes["observation.damping"] == (3,)
    assert ds.features["observation.phase"]["dtype"] == ds.features["coach.reason"]["dtype"] == "string"
    item = ds[0]
    assert item["observation.images.wrist"].shape == (3, 224, 224)  # lerobot's CHW float in [0, 1]
    assert item["task"] == PushBox.task.instruction


@pytest.mark.parametrize("episode", [0, 1])
def test_frames_are_the_trace(evaluated: Path, episode: int) -> None:
    ds = _load(evaluated / DATASET_DIR)
    lines = [json.loads(s) for s in (evaluated / DATASET_DIR / EPISODES_META).read_text().splitlines()]
    assert [(m["task"], m["stage"], m["seed"]) for m in lines] == [
        ("R1", "baseline", 0),
        ("R1", "adaptor", 0),
    ]
    meta = lines[episode]
    results = {r["stage"]: r for r in json.loads((evaluated / "results.json").read_text())["episodes"]}
    assert meta["outcome"] == results[meta["stage"]]["outcome"] and meta["steps"] == STEPS
    trace = load_trace(evaluated / "traces" / f"R1_{meta['stage']}_0.npz")
    n = STEPS - 1
    start = episode * n
    rows = [ds[start + k] for k in range(n)]
    assert [int(r["episode_index"]) for r in rows] == [episode] * n
    assert [int(r["frame_index"]) for r in rows] == list(range(n))

    def col(key: str) -> np.ndarray:
        return np.stack([r[key].numpy() for r in rows])

    # frame k: observed after env step k; the action is the row executed at step k + 1
    np.testing.assert_allclose(col("observation.wrench"), trace["wrench_n"][:n], rtol=1e-6, atol=1e-5)
    k = int(np.argmax(np.abs(trace["wrench_n"][:n, :3]).max(1)))  # the frame of the largest force
    assert abs(float(rows[k]["observation.wrench"][0]) - trace["wrench_n"][k, 0]) < 1e-4
    np.testing.assert_allclose(col("action"), trace["action"][1 : n + 1], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(col("observation.stiffness"), trace["stiffness_n_per_m"][:n], rtol=1e-6)
    np.testing.assert_allclose(col("observation.damping"), trace["damping_ns_per_m"][:n], rtol=1e-6)
    state = col("observation.state")
    np.testing.assert_allclose(state[:, :3], trace["ee_pos_m"][:n], atol=1e-6)
    np.testing.assert_allclose(state[:, 6:13], trace["joint_pos_rad"][:n], atol=1e-6)
    assert [r["observation.phase"] for r in rows] == [str(p) for p in trace["phase"][:n]]
    reasons = [r["coach.reason"] for r in rows]
    if meta["stage"] == "baseline":
        assert set(reasons) == {""} and (col("observation.stiffness") == 2000.0).all()
        assert meta["advice_log"] == []
    else:  # the offline coach answers within the first steps; each frame names the advice in effect
        assert meta["advice_log"] and all(reasons[2:])
        assert set(reasons) <= {""} | {a["reason"] for a in meta["advice_log"]}
        assert len(set(col("observation.stiffness")[:, 2])) > 1  # the gains moved
    # images: the env's renders as the bundle kept them, through lerobot's PNG round trip
    frames, _ = load_bundle(bundle_path(evaluated, f"R1_{meta['stage']}_0"))
    for cam in ("wrist", "overview"):
        imgs = np.stack(
            [np.round(r[f"observation.images.{cam}"].numpy() * 255).astype(np.uint8) for r in rows]
        )
        np.testing.assert_array_equal(imgs.transpose(0, 2, 3, 1), frames[f"observation.images.{cam}"])
        assert imgs.std() > 10  # not blank


def test_eval_resume_rebuilds_the_dataset(evaluated: Path, tmp_path: Path) -> None:
    """A resumed eval's dataset holds the episodes of both runs, in task, seed, stage order."""
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(evaluated, out)
    res = run_cli(
        "eval", "--tasks", "R1", "--episodes", "2", "--seed", "0", "--max-steps", str(STEPS),
        "--workers", "1", "--no-plots", "--record", "lerobot", "--out", str(out), "--resume",
        env=ENV, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    ds = _load(out / DATASET_DIR)
    assert ds.num_episodes == 4 and ds.num_frames == 4 * (STEPS - 1)
    lines = [json.loads(s) for s in (out / DATASET_DIR / EPISODES_META).read_text().splitlines()]
    assert [(m["stage"], m["seed"]) for m in lines] == [
        ("baseline", 0), ("adaptor", 0), ("baseline", 1), ("adaptor", 1),
    ]  # fmt: skip


def test_record_demos(tmp_path: Path) -> None:
    """``compliantvla record``: R2 demonstrations from the clean stand-in, under the adaptor."""
    pytest.importorskip("lerobot")
    res = run_cli(
        "record", "--task", "R2", "--episodes", "2", "--max-steps", "16", "--workers", "1",
        "--out", str(tmp_path), env=ENV, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "R2 adaptor: 2 episodes (2 timeout)" in res.stdout
    ds = _load(tmp_path / DATASET_DIR)
    assert ds.num_episodes == 2 and ds.num_frames == 2 * 15 and ds.fps == 20
    assert ds[0]["task"] == WipeBoard.task.instruction
    rec = json.loads((tmp_path / "record.json").read_text())
    assert rec["meta"]["severity"] == 0.0 and [e["seed"] for e in rec["episodes"]] == [0, 1]
    lines = [json.loads(s) for s in (tmp_path / DATASET_DIR / EPISODES_META).read_text().splitlines()]
    assert {m["stage"] for m in lines} == {"adaptor"} and [m["seed"] for m in lines] == [0, 1]
    # --successes-only: short episodes never succeed: no dataset, one line, exit 1
    out = tmp_path / "only"
    res = run_cli(
        "record", "--task", "R2", "--episodes", "1", "--max-steps", "4", "--workers", "1",
        "--successes-only", "--out", str(out), env=ENV, timeout=300,
    )  # fmt: skip
    assert res.returncode == 1
    assert res.stderr.strip() == "compliantvla record: no successful episode: no dataset written"
    assert not (out / DATASET_DIR).exists()


_NO_LEROBOT = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name == "lerobot" or name.startswith("lerobot."):
            raise ImportError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, _Block())
from compliantvla.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize(
    "args",
    [
        ["eval", "--tasks", "R1", "--episodes", "1", "--record", "lerobot"],
        ["run", "--task", "R1", "--record", "video,lerobot"],
        ["record", "--task", "R1", "--episodes", "1"],
    ],
)
def test_without_lerobot_one_line(tmp_path: Path, args: list[str]) -> None:
    res = subprocess.run(
        [sys.executable, "-c", _NO_LEROBOT, *args, "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env={**os.environ, **ENV},
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith(f"compliantvla {args[0]}: ")
    assert "pip install -e '.[lerobot]'" in lines[0] and "lerobot==0.4.4" in lines[0]
    assert not (tmp_path / "out" / "traces").exists()  # said before any episode ran
