"""LeRobot-format datasets of episodes (``--record lerobot``, ``compliantvla record``).

The paper's "force-torque-impedance-scenario" dataset, from our runs: every episode an eval, a run
or ``compliantvla record`` played becomes one LeRobot episode (codebase v3.0, written with
lerobot's own ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``), at the env step rate
(20 fps on the MuJoCo tasks). Frames, for env steps k = 0 .. n-2 of an episode of n steps:

==============================  =========  ==================================================================
feature                          shape      what (units; frames: robot base frame)
==============================  =========  ==================================================================
observation.images.wrist         H x W x 3  wrist camera after env step k (RGB uint8, upright; only where the
observation.images.overview                 env renders; the MuJoCo tasks: 224 x 224)
observation.state                14         TCP position [m], TCP axis-angle [rad], 7 arm joints [rad], the
                                            gripper as last commanded (-1 open .. +1 closed)
observation.wrench               6          the wrist wrench the 30 N rule judges [N, Nm]
observation.stiffness            3          applied translational stiffness K = diag(kx, ky, kz) [N/m]
observation.damping              3          translational damping D [N s/m]
observation.alpha                3          the force-adaptive factor (1 in the baseline stage)
observation.phase                string     the coach's phase in effect ("" in the baseline stage)
coach.reason                     string     the reason of the coach's advice in effect ("" before the first)
action                           7          the EE-delta row the env executed next, at step k+1:
                                            [dx dy dz drx dry drz gripper], 0.05 m / 0.5 rad per unit
==============================  =========  ==================================================================

So frame k pairs what was observed after step k with the row executed from there, as a policy
trained on the dataset sees it (the state after the last step has no row and is left out; so is
the reset state before the first, which no trace holds). ``task`` is the task's instruction.
``meta/compliantvla_episodes.jsonl`` (one line per LeRobot episode, in episode order) adds what
LeRobot's own episode table has no column for: task id, stage, seed, severity, outcome and its
reason, policy, coach, and the coach's whole advice log (time, phase, K, D, reason, source).

Images are stored as LeRobot ``image`` features (PNG inside the parquet files, as openpi's LIBERO
conversion does), not ``video``: decoding lerobot's videos needs torchcodec or torchvision's video
reader, and neither exists for our CPU torch.

How episodes get there: each episode (in whichever worker runs it) keeps its camera images through
``LeRobotFrames`` (a ``protocol.FrameSink``) and writes one bundle, ``lerobot_episodes/<task>_<stage>_
<seed>.npz`` (the frames above, compressed), beside its trace; the process that ran the evaluation
then builds the dataset from the bundles in episode order (``write_dataset``, into a temporary folder
renamed into place: never half-written). ``eval --resume`` rebuilds it from the old and new bundles.

Installing lerobot (the ``lerobot`` extra, then two packages without their dependencies; see
``scripts/setup.sh``): lerobot 0.4.4 declares torch < 2.11, rerun-sdk < 0.27 and a robot stack we do
not need, so it goes in with ``--no-deps`` beside the few packages its dataset code imports. Its
``torchvision`` is PyPI's CUDA build (the only one there for torch 2.13), whose C++ operators cannot
load next to the CPU torch; ``import_lerobot`` declares the two operator schemas torchvision's
Python code registers fake kernels for (``torchvision::nms``, ``::qnms``) so that it imports. Calling
them would fail loudly ("no kernel"); lerobot's dataset code never does.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from compliantvla.envs.base import Env
    from compliantvla.evaluation.protocol import FrameInfo, FrameSink

__all__ = [
    "BUNDLE_DIR",
    "CAMERAS",
    "DATASET_DIR",
    "EPISODES_META",
    "INSTALL_HINT",
    "DatasetSummary",
    "LeRobotFrames",
    "LeRobotUnavailableError",
    "bundle_path",
    "episode_frames",
    "import_lerobot",
    "load_bundle",
    "save_bundle",
    "write_dataset",
]

DATASET_DIR = "lerobot"  # the dataset, in an eval's (or severity's) output folder
BUNDLE_DIR = "lerobot_episodes"  # one bundle per episode beside it
EPISODES_META = "meta/compliantvla_episodes.jsonl"  # inside the dataset
CAMERAS = ("wrist", "overview")
INSTALL_HINT = (
    "pip install -e '.[lerobot]' && pip install --no-deps torchvision==0.28.0 lerobot==0.4.4 "
    "(the lerobot lines of scripts/setup.sh)"
)
STATE_NAMES = [
    "x_m",
    "y_m",
    "z_m",
    "rx_rad",
    "ry_rad",
    "rz_rad",
    *(f"q{i}_rad" for i in range(1, 8)),
    "gripper",
]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
# per-frame float32 vectors: feature name -> the names of its entries (with their units)
VECTOR_FEATURES: dict[str, list[str]] = {
    "observation.state": STATE_NAMES,
    "observation.wrench": ["fx_n", "fy_n", "fz_n", "tx_nm", "ty_nm", "tz_nm"],
    "observation.stiffness": ["kx_n_per_m", "ky_n_per_m", "kz_n_per_m"],
    "observation.damping": ["dx_ns_per_m", "dy_ns_per_m", "dz_ns_per_m"],
    "observation.alpha": ["alpha_x", "alpha_y", "alpha_z"],
    "action": ACTION_NAMES,
}
STRING_FEATURES = ("observation.phase", "coach.reason")
ROBOT_TYPES = {"mujoco": "franka_fr3", "libero": "franka_panda", "maniskill": "franka_panda"}


class LeRobotUnavailableError(ImportError):
    """lerobot (the ``lerobot`` extra) is not installed; the message says how to install it."""


_TORCHVISION_SCHEMAS = (  # the operators torchvision's _meta_registrations needs to exist
    "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
)
_torchvision_lib: Any = None  # the torch.library.Library holding them (alive as long as the process)


def _import_torchvision() -> None:
    """``import torchvision``; with a torchvision whose C++ operators do not load (PyPI's CUDA build
    beside our CPU torch) declare the operator schemas its Python code expects, then import again."""
    global _torchvision_lib
    try:
        import torchvision

        return
    except RuntimeError as err:
        if "torchvision::" not in str(err):
            raise
    for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
        del sys.modules[name]  # the half-imported package
    import torch

    _torchvision_lib = torch.library.Library("torchvision", "DEF")
    for schema in _TORCHVISION_SCHEMAS:
        _torchvision_lib.define(schema)
    import torchvision  # noqa: F401


def import_lerobot() -> type:
    """lerobot's ``LeRobotDataset`` class, or ``LeRobotUnavailableError`` saying how to install it."""
    try:
        import lerobot  # noqa: F401
    except ImportError as err:
        raise LeRobotUnavailableError(
            f"--record lerobot and `compliantvla record` need lerobot ({err}): {INSTALL_HINT}",
            name="lerobot",
        ) from None
    try:
        _import_torchvision()
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as err:
        raise LeRobotUnavailableError(
            f"lerobot is installed but its dataset code does not import ({err}): {INSTALL_HINT}",
            name="lerobot",
        ) from None
    return LeRobotDataset


class LeRobotFrames:
    """A ``protocol.FrameSink`` keeping both camera images of every env step for the dataset, and
    passing every ``video_every_steps``-th step on to ``video`` (``--record video`` too), so one
    render serves both.

    ``run_episode`` calls ``add_frame`` after every env step (the recording's ``video_every_steps``
    must be 1); the caller closes ``video`` itself. ``save`` writes the episode's bundle.
    """

    def __init__(self, video: FrameSink | None = None, video_every_steps: int = 1) -> None:
        self.video = video
        self.video_every_steps = int(video_every_steps)
        self.images: dict[str, list[np.ndarray]] = {cam: [] for cam in CAMERAS}
        self.calls = 0

    def add_frame(self, images: dict[str, np.ndarray], info: FrameInfo) -> None:
        """Keep this step's images; forward them to the video on its own steps."""
        for cam in CAMERAS:
            if cam in images:
                self.images[cam].append(np.asarray(images[cam], dtype=np.uint8))
        if self.video is not None and self.calls % self.video_every_steps == 0:
            self.video.add_frame(images, info)
        self.calls += 1

    def save(
        self, path: str | os.PathLike[str], trace: dict[str, Any], record: dict[str, Any], env: Env
    ) -> int:
        """Write the episode's bundle (``save_bundle``) to ``path``; returns its frame count."""
        from compliantvla import tasks

        entry = tasks.TASKS.get(env.task.task_id)
        frames = episode_frames(trace, record, self.images)
        save_bundle(
            path,
            frames,
            record,
            instruction=env.task.instruction,
            fps=env.task.control_hz,
            backend=entry.backend if entry is not None else "",
        )
        return len(frames["action"])


def _reasons_at(times_s: np.ndarray, advice_log: list[dict] | None) -> np.ndarray:
    """The reason of the advice in effect at each time: the last one received at or before it."""
    out = np.full(len(times_s), "", dtype=object)
    if not advice_log:
        return out
    log = sorted(advice_log, key=lambda e: float(e["received_s"]))
    received = np.array([float(e["received_s"]) for e in log])
    idx = np.searchsorted(received, np.asarray(times_s, dtype=np.float64) + 1e-9, side="right") - 1
    for i, j in enumerate(idx):
        if j >= 0:
            out[i] = str(log[j].get("reason", ""))
    return out


def episode_frames(
    trace: dict[str, Any], record: dict[str, Any], images: dict[str, list[np.ndarray]] | None = None
) -> dict[str, np.ndarray]:
    """The dataset frames of one episode (the module docstring's table): frame k holds what was
    observed after env step k and the row executed at step k+1, k = 0 .. n-2.

    ``trace``/``record``: ``run_episode``'s; ``images``: per camera, one image per env step
    (``LeRobotFrames.images``), or none. Keys: the feature names, ``observation.images.<cam>`` where
    the images are there, and ``time_s`` (episode time of each frame's observation [s]).
    """
    n_steps = len(trace["time_s"])
    m = max(n_steps - 1, 0)
    f32 = np.float32
    state = np.concatenate(
        [
            trace["ee_pos_m"][:m],
            trace["ee_rotvec_rad"][:m],
            trace["joint_pos_rad"][:m],
            np.asarray(trace["gripper"])[:m, None],
        ],
        axis=1,
    )
    frames: dict[str, np.ndarray] = {
        "time_s": np.asarray(trace["time_s"][:m], dtype=np.float64),
        "observation.state": state.astype(f32),
        "observation.wrench": np.asarray(trace["wrench_n"][:m], dtype=f32),
        "observation.stiffness": np.asarray(trace["stiffness_n_per_m"][:m], dtype=f32),
        "observation.damping": np.asarray(trace["damping_ns_per_m"][:m], dtype=f32),
        "observation.alpha": np.asarray(trace["alpha"][:m], dtype=f32),
        "observation.phase": np.asarray([str(p) for p in trace["phase"][:m]], dtype=object),
        "coach.reason": _reasons_at(trace["time_s"][:m], record.get("advice_log")),
        "action": np.asarray(trace["action"][1 : m + 1], dtype=f32),
    }
    for cam, imgs in (images or {}).items():
        if not imgs:
            continue
        if len(imgs) != n_steps:
            raise ValueError(f"{cam} camera: {len(imgs)} images for {n_steps} env steps")
        frames[f"observation.images.{cam}"] = np.stack(imgs[:m]) if m else np.zeros((0, 1, 1, 3), np.uint8)
    return frames


# --- bundles: one episode's frames, written where the episode ran ----------------------------------

META_KEYS = ("task", "stage", "seed", "severity", "outcome", "reason", "steps", "policy", "coach")


def bundle_path(out_dir: str | os.PathLike[str], name: str) -> Path:
    """Where the bundle of episode ``name`` (``<task>_<stage>_<seed>``) of an output folder goes."""
    return Path(out_dir) / BUNDLE_DIR / f"{name}.npz"


def save_bundle(
    path: str | os.PathLike[str],
    frames: dict[str, np.ndarray],
    record: dict[str, Any],
    instruction: str,
    fps: float,
    backend: str,
) -> None:
    """One episode's frames and what the dataset's episode metadata needs, as a compressed ``.npz``
    written via a temporary file and a rename."""
    from compliantvla.evaluation import report
    from compliantvla.evaluation.runner import save_npz

    meta = {k: record.get(k) for k in META_KEYS}
    meta.update(
        instruction=instruction,
        fps=float(fps),
        backend=backend,
        advice_log=record.get("advice_log") or [],
    )
    arrays = {k: (v.astype(str) if v.dtype == object else v) for k, v in frames.items()}
    arrays["meta_json"] = np.asarray(json.dumps(report.to_jsonable(meta)))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_npz(path, arrays)


def load_bundle(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(frames, meta) of a bundle ``save_bundle`` wrote."""
    with np.load(path, allow_pickle=False) as z:
        frames = {k: z[k] for k in z.files if k != "meta_json"}
        meta = json.loads(str(z["meta_json"]))
    return frames, meta


# --- the dataset ---------------------------------------------------------------------------------


@dataclass
class DatasetSummary:
    """What ``write_dataset`` wrote: episodes and frames in the dataset, bundles skipped (no frames,
    or not kept), the dataset folder and its size on disk."""

    root: Path
    episodes: int = 0
    frames: int = 0
    skipped: list[str] = field(default_factory=list)
    size_bytes: int = 0


def _features(frames: dict[str, np.ndarray]) -> dict[str, dict]:
    feats: dict[str, dict] = {}
    for cam in CAMERAS:
        key = f"observation.images.{cam}"
        if key in frames:
            feats[key] = {
                "dtype": "image",
                "shape": tuple(int(v) for v in frames[key].shape[1:]),
                "names": ["height", "width", "channel"],
            }
    for key, names in VECTOR_FEATURES.items():
        feats[key] = {"dtype": "float32", "shape": (len(names),), "names": names}
    for key in STRING_FEATURES:
        feats[key] = {"dtype": "string", "shape": (1,), "names": None}
    return feats


def _dir_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def write_dataset(
    root: str | os.PathLike[str],
    bundles: list[str | os.PathLike[str]],
    repo_id: str = "compliantvla/episodes",
    keep_outcomes: tuple[str, ...] | None = None,
) -> DatasetSummary:
    """Build the LeRobot dataset at ``root`` from episode bundles, in the order given (an old one
    there is replaced; it is written beside and renamed into place).

    ``keep_outcomes``: only episodes with these outcomes (e.g. ``("success",)`` for demonstrations);
    None keeps all. Episodes without frames (ended before their second step) are skipped. Every
    bundle must have the same cameras and image size (one dataset, one feature set).
    """
    LeRobotDataset = import_lerobot()
    from datasets.utils.logging import disable_progress_bar

    disable_progress_bar()  # one "Map" bar per episode otherwise
    root = Path(root)
    summary = DatasetSummary(root=root)
    tmp = root.with_name(f".{root.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    ds = None
    features: dict[str, dict] | None = None
    episode_lines: list[str] = []
    try:
        for path in bundles:
            frames, meta = load_bundle(path)
            name = Path(path).stem
            n = len(frames["action"])
            if n == 0 or (keep_outcomes is not None and meta["outcome"] not in keep_outcomes):
                summary.skipped.append(name)
                continue
            feats = _features(frames)
            if ds is None:
                features = feats
                ds = LeRobotDataset.create(
                    repo_id,
                    fps=round(meta["fps"]),
                    features=features,
                    root=tmp,
                    robot_type=ROBOT_TYPES.get(meta.get("backend", ""), "franka"),
                    use_videos=False,
                    video_backend="pyav",  # never used (image features); skips the torchcodec probe
                )
            elif feats != features:
                raise ValueError(
                    f"{name}: its cameras differ from the first episode's ({_shapes(feats)} vs "
                    f"{_shapes(features)}); record such tasks into separate --out folders"
                )
            for k in range(n):
                frame: dict[str, Any] = {key: frames[key][k] for key in features}
                for key in STRING_FEATURES:
                    frame[key] = str(frame[key])
                frame["task"] = meta["instruction"]
                ds.add_frame(frame)
            ds.save_episode()
            line = {"episode_index": summary.episodes, "name": name, "frames": n}
            line.update({k: meta.get(k) for k in (*META_KEYS, "instruction", "backend", "advice_log")})
            episode_lines.append(json.dumps(line))
            summary.episodes += 1
            summary.frames += n
        if ds is None:
            raise ValueError(f"no episode to write into {root} (none had 2 env steps, or none was kept)")
        ds.finalize()
        (tmp / EPISODES_META).write_text("".join(f"{line}\n" for line in episode_lines))
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary.size_bytes = _dir_bytes(root)
    return summary


def _shapes(features: dict[str, dict] | None) -> str:
    return (
        ", ".join(
            f"{k.rsplit('.', 1)[-1]} {'x'.join(map(str, v['shape']))}"
            for k, v in (features or {}).items()
            if v["dtype"] == "image"
        )
        or "no cameras"
    )
