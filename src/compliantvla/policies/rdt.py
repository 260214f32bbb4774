"""RDT-1B (thu-ml/RoboticsDiffusionTransformer) on ManiSkill, served over the openpi protocol.

RDT has no standard policy server: its ManiSkill evaluation (``eval_sim/eval_rdt_maniskill.py`` with
``scripts/maniskill_model.py``) runs the model in the simulator's process. We split it the openpi
way: :class:`RDTServerPolicy` wraps RDT's ``RoboticDiffusionTransformerModel`` on the GPU machine and
is served by ``compliantvla serve --policy compliantvla.policies.rdt:from_env``; :class:`RDTClient`
is the robot/sim side. The mapping, as RDT's ManiSkill script does it:

Observation (what RDT's ManiSkill checkpoint was fine-tuned on):

- proprio: ManiSkill Panda ``obs["agent"]["qpos"][:, :-1]``: the 7 arm joint positions [rad] and
  the first finger position [m] (8 values; the second finger mirrors the first). RDT normalises
  them with its ManiSkill ``DATA_STAT`` bounds and writes them into the right-arm joint and
  ``right_gripper_open`` slots of its 128-dim unified state vector.
- images: a window of the two most recent frames of ONE camera, ManiSkill's human render camera
  (``env.render()``), each followed by two empty wrist-camera slots, i.e. six slots
  ``[prev, None, None, current, None, None]``; RDT fills empty slots with a background image in the
  SigLIP mean colour. At the first step the previous frame is empty too. We send our ``overview``
  camera as that camera.
- language: a T5-XXL embedding of a fixed sentence per task (``MANISKILL_INSTRUCTIONS``, RDT's
  ``task2lang``; note that its PlugCharger-v1 sentence describes AssemblingKits); the server caches
  one embedding per prompt.
- control frequency 25 Hz is passed to the model (``control_frequency=25``).

Action: RDT predicts 64 rows in ManiSkill's ``pd_joint_pos`` action space: 7 absolute joint
position targets [rad] and the gripper in [-1, 1] (ManiSkill's normalised mimic-gripper target,
+1 open, -1 closed). The script executes every 4th row (16 rows; "RDT is trained to predict
interpolated 64 steps"), open-loop, before the next query.

Our action format is end-effector deltas (``policies/base.py``), so :class:`RDTClient` converts:
with ``fk(q) -> (base_p_tcp [m], base_R_tcp)`` of the robot the actions are meant for, row k becomes
``(p_k - p_{k-1}) / 0.05`` and ``log(R_k R_{k-1}^T) / 0.5`` (base frame), with ``(p_{-1}, R_{-1})``
the pose at the observed joint positions, clipped to [-1, 1], and ``gripper = -g`` (ours: +1
closed). The joint targets ride along in ``ActionChunk.info["joint_targets_rad"]``. Executed
through our impedance controller, the arm tracks these Cartesian deltas, not the joint targets;
the redundancy (elbow) is left to the controller's nullspace term.

Wire format (the openpi protocol, msgpack-numpy):

- request: ``"observation/exterior_image"`` uint8 HxWx3, ``"observation/exterior_image_prev"``
  the same or ``None``, ``"observation/qpos"`` float64 (8,), ``"prompt"`` str;
- reply: ``"actions"`` (16, 8) float32 joint targets + gripper, ``"action_space": "joint_pos"``.

Needs from the observation: ``obs.joint_pos_rad`` (7 joint positions; our MuJoCo scenes fill it).
An env that leaves it ``None`` makes :class:`RDTClient` raise a :class:`PolicyError` saying so
(the episode ends as ``error``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np

from compliantvla.formats import (
    ACTION_DIM,
    POSITION_SCALE_M,
    ROTATION_SCALE_RAD,
    ActionChunk,
    Observation,
    PolicyError,
)
from compliantvla.rotations import mat_to_rotvec

RDT_CONTROL_HZ = 25
RDT_CHUNK_ROWS = 64
RDT_ROW_STRIDE = 4  # RDT's ManiSkill script executes actions[::4]
RDT_JOINT_ACTION_DIM = 8  # 7 joint targets [rad] + gripper [-1 closed .. +1 open]
RDT_PROPRIO_DIM = 8  # 7 joint positions [rad] + first finger position [m]

# RDT's eval_rdt_maniskill.py ``task2lang`` for the ManiSkill tasks of our suite.
MANISKILL_INSTRUCTIONS = {
    "PegInsertionSide-v1": (
        "Pick up a orange-white peg and insert the orange end into the box with a hole in it."
    ),
    "PlugCharger-v1": (
        "Pick up one of the misplaced shapes on the board/kit and insert it into the correct empty slot."
    ),
}

ForwardKinematics = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


# --- mapping --------------------------------------------------------------------------------------


def joint_targets_to_ee_deltas(
    joint_targets: np.ndarray, joint_pos_rad: np.ndarray, fk: ForwardKinematics
) -> np.ndarray:
    """RDT rows ``(N, 8)`` [7 joint targets rad, gripper +1 open] -> our ``(N, 7)`` EE-delta rows.

    Row k is the TCP motion from target k-1 (row 0: from the pose at ``joint_pos_rad``) to target k
    in the base frame, in our units (0.05 m / 0.5 rad per unit), clipped to [-1, 1]; the gripper
    sign is flipped (ours: -1 open .. +1 closed).
    """
    targets = np.asarray(joint_targets, dtype=np.float64)
    if targets.ndim != 2 or targets.shape[1] != RDT_JOINT_ACTION_DIM or targets.shape[0] == 0:
        raise PolicyError(
            f"RDT actions must have shape (horizon, {RDT_JOINT_ACTION_DIM}), got {targets.shape}"
        )
    if not np.all(np.isfinite(targets)):
        row, col = np.argwhere(~np.isfinite(targets))[0]
        raise PolicyError(f"non-finite RDT action at row {row}, column {col}")
    prev_pos, prev_rot = fk(np.asarray(joint_pos_rad, dtype=np.float64)[:7])
    rows = np.empty((targets.shape[0], ACTION_DIM))
    for k, target in enumerate(targets):
        pos, rot = fk(target[:7])
        rows[k, :3] = (pos - prev_pos) / POSITION_SCALE_M
        rows[k, 3:6] = mat_to_rotvec(rot @ prev_rot.T) / ROTATION_SCALE_RAD
        rows[k, 6] = -target[7]
        prev_pos, prev_rot = pos, rot
    return np.clip(rows, -1.0, 1.0)


def mujoco_forward_kinematics(model: Any, site: str = "tcp", n_joints: int = 7) -> ForwardKinematics:
    """``fk(q)`` for a MuJoCo model whose first ``n_joints`` qpos are the arm (our Franka scenes).

    Uses its own ``MjData`` (safe to call from the prefetch thread while the env steps); the base
    frame is MuJoCo's world frame, as in our scenes.
    """
    import mujoco

    data = mujoco.MjData(model)
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if site_id < 0:
        raise ValueError(f"MuJoCo model has no site {site!r}")

    def fk(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        data.qpos[:n_joints] = q
        mujoco.mj_kinematics(model, data)
        return data.site_xpos[site_id].copy(), data.site_xmat[site_id].reshape(3, 3).copy()

    return fk


def rdt_request(
    obs: Observation, previous_image: np.ndarray | None, prompt: str | None = None
) -> dict[str, Any]:
    """The openpi-protocol request for :class:`RDTServerPolicy` (see the module docstring)."""
    joint_pos = getattr(obs, "joint_pos_rad", None)
    if joint_pos is None:
        raise PolicyError(
            "RDT-1B's ManiSkill checkpoint acts in joint space and needs the joint positions, but this "
            "env's Observation has no joint_pos_rad"
        )
    if "overview" not in obs.images:
        raise PolicyError(
            f"RDT needs the overview camera image (have {sorted(obs.images)}); observe with images"
        )
    image = np.ascontiguousarray(obs.images["overview"], dtype=np.uint8)
    qpos = np.concatenate([np.asarray(joint_pos, dtype=np.float64)[:7], [float(np.asarray(obs.state)[6])]])
    return {
        "observation/exterior_image": image,
        "observation/exterior_image_prev": previous_image,
        "observation/qpos": qpos,
        "prompt": str(obs.instruction if prompt is None else prompt),
    }


# --- robot / sim side -----------------------------------------------------------------------------


class RDTClient:
    """A Policy for an :class:`RDTServerPolicy` behind ``compliantvla serve`` (openpi protocol).

    Args:
        forward_kinematics: ``fk(q) -> (base_p_tcp, base_R_tcp)`` of the robot RDT's actions are for.
        host, port, api_key: the server (see :class:`~compliantvla.policies.openpi.OpenPIClient`).
        prompt: instruction sent instead of ``obs.instruction`` (e.g. ``MANISKILL_INSTRUCTIONS[...]``).
        client_kwargs: passed to ``OpenPIClient`` (retries, timeouts, ``connect``, frame limit).
    """

    is_local: ClassVar[bool] = False
    needs_images: ClassVar[bool] = True

    def __init__(
        self,
        forward_kinematics: ForwardKinematics,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        *,
        api_key: str | None = None,
        name: str = "rdt-1b",
        prompt: str | None = None,
        **client_kwargs: Any,
    ) -> None:
        from compliantvla.policies.openpi import OpenPIClient

        self.name = name
        self.fk = forward_kinematics
        self.prompt = prompt
        self.client = OpenPIClient(host, port, api_key=api_key, name=name, obs_adapter=None, **client_kwargs)
        self._previous_image: np.ndarray | None = None

    @property
    def metadata(self) -> dict[str, Any]:
        """The server's metadata frame."""
        return self.client.metadata

    def reset(self, seed: int) -> None:
        """New episode: forget the previous frame, reconnect if needed."""
        self._previous_image = None
        self.client.reset(seed)

    def close(self) -> None:
        """Close the connection."""
        self.client.close()

    def infer(self, obs: Observation) -> ActionChunk:
        """Query RDT with the two-frame window and convert its joint targets to EE-delta rows."""
        request = rdt_request(obs, self._previous_image, self.prompt)
        response, latency_s = self.client.exchange(request)
        self._previous_image = request["observation/exterior_image"]
        if "actions" not in response:
            raise PolicyError(f"reply from {self.client.uri} has no 'actions' (got {sorted(response)})")
        joint_targets = np.asarray(response["actions"], dtype=np.float64)
        rows = joint_targets_to_ee_deltas(joint_targets, request["observation/qpos"][:7], self.fk)
        info = {key: value for key, value in response.items() if key != "actions"}
        info["joint_targets_rad"] = joint_targets
        return ActionChunk(actions=rows, latency_s=latency_s, info=info)


# --- GPU side -------------------------------------------------------------------------------------


def _to_numpy(value: Any) -> np.ndarray:
    """A torch tensor (any device/dtype) or array -> float32 numpy."""
    if hasattr(value, "detach"):
        value = value.detach().float().cpu().numpy()
    return np.asarray(value, dtype=np.float32)


class RDTServerPolicy:
    """Wraps RDT's ``RoboticDiffusionTransformerModel`` (``scripts/maniskill_model.py``) for serving.

    ``model`` needs RDT's two methods: ``encode_instruction(text)`` -> embedding and
    ``step(proprio, images, text_embeds)`` -> (1, 64, 8) joint-space actions, where ``proprio`` is
    (1, 8) and ``images`` the six PIL-or-None slots. ``proprio_to_model`` turns the (1, 8) float32
    array into what ``step`` takes (a torch tensor for the real model).
    """

    name = "rdt-1b-maniskill"

    def __init__(
        self,
        model: Any,
        *,
        proprio_to_model: Callable[[np.ndarray], Any] | None = None,
        row_stride: int = RDT_ROW_STRIDE,
    ) -> None:
        self.model = model
        self.proprio_to_model = proprio_to_model or (lambda arr: arr)
        self.row_stride = int(row_stride)
        self._embeddings: dict[str, Any] = {}
        self.metadata = {"policy_name": self.name, "action_space": "joint_pos", "control_hz": RDT_CONTROL_HZ}

    def reset(self, seed: int) -> None:
        """Nothing per episode: the frame window travels with each request."""

    def infer(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """One RDT query; returns ``{"actions": (16, 8), "action_space": "joint_pos"}``."""
        from PIL import Image

        qpos = np.asarray(request["observation/qpos"], dtype=np.float32).reshape(-1)
        if qpos.shape != (RDT_PROPRIO_DIM,):
            raise ValueError(f"observation/qpos must have {RDT_PROPRIO_DIM} entries, got {qpos.shape}")
        current = request["observation/exterior_image"]
        previous = request.get("observation/exterior_image_prev")
        frames = [
            Image.fromarray(np.asarray(img, dtype=np.uint8)) if img is not None else None
            for img in (previous, current)
        ]
        images = [frames[0], None, None, frames[1], None, None]
        prompt = str(request["prompt"])
        if prompt not in self._embeddings:
            self._embeddings[prompt] = self.model.encode_instruction(prompt)
        raw = self.model.step(self.proprio_to_model(qpos[None, :]), images, self._embeddings[prompt])
        actions = _to_numpy(raw).reshape(-1, RDT_JOINT_ACTION_DIM)[:: self.row_stride]
        return {"actions": actions, "action_space": "joint_pos"}


def from_env() -> RDTServerPolicy:  # pragma: no cover - needs RDT's code, torch, a GPU and weights
    """Build the real RDT ManiSkill policy on the GPU machine, from environment variables.

    ``RDT_ROOT`` (a checkout of thu-ml/RoboticsDiffusionTransformer, put on ``sys.path``),
    ``RDT_PRETRAINED`` (the fine-tuned ManiSkill checkpoint, ``.pt`` or ``.safetensors``),
    optional ``RDT_CONFIG`` (default ``$RDT_ROOT/configs/base.yaml``), ``RDT_TEXT_ENCODER``
    (default ``google/t5-v1_1-xxl``), ``RDT_VISION_ENCODER`` (default
    ``google/siglip-so400m-patch14-384``). Serve it with
    ``compliantvla serve --policy compliantvla.policies.rdt:from_env --host 0.0.0.0``.
    A required variable that is not set is a ``ValueError`` naming it (one line from the CLI).
    """
    missing = [name for name in ("RDT_ROOT", "RDT_PRETRAINED") if not os.environ.get(name)]
    if missing:
        raise ValueError(
            f"environment variable{'s' if len(missing) > 1 else ''} {' and '.join(missing)} "
            f"{'are' if len(missing) > 1 else 'is'} not set (RDT_ROOT: a checkout of "
            "thu-ml/RoboticsDiffusionTransformer; RDT_PRETRAINED: the fine-tuned ManiSkill checkpoint)"
        )
    import sys

    import torch
    import yaml

    root = os.environ["RDT_ROOT"]
    sys.path.insert(0, root)
    from scripts.maniskill_model import create_model  # RDT's own module

    with open(os.environ.get("RDT_CONFIG", os.path.join(root, "configs", "base.yaml"))) as fp:
        config = yaml.safe_load(fp)
    model = create_model(
        args=config,
        dtype=torch.bfloat16,
        pretrained=os.environ["RDT_PRETRAINED"],
        pretrained_text_encoder_name_or_path=os.environ.get("RDT_TEXT_ENCODER", "google/t5-v1_1-xxl"),
        pretrained_vision_encoder_name_or_path=os.environ.get(
            "RDT_VISION_ENCODER", "google/siglip-so400m-patch14-384"
        ),
    )
    return RDTServerPolicy(model, proprio_to_model=lambda arr: torch.from_numpy(arr))
