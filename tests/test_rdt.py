"""RDT-1B adapter: the joint-space -> EE-delta mapping, the server wrapper's model inputs (as RDT's
ManiSkill eval script builds them), and the client through our openpi-protocol server."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from compliantvla.controller import orientation_error
from compliantvla.envs.base import Observation
from compliantvla.envs.mujoco.robot import HOME_Q_RAD, franka_spec
from compliantvla.formats import PolicyError, row_to_target
from compliantvla.policies.rdt import (
    RDT_CHUNK_ROWS,
    RDTClient,
    RDTServerPolicy,
    joint_targets_to_ee_deltas,
    mujoco_forward_kinematics,
)
from compliantvla.policies.server import PolicyServer

FAST = {"connect_tries": 3, "connect_backoff_s": 0.01, "connect_backoff_max_s": 0.02, "open_timeout_s": 2.0}


@pytest.fixture(scope="module")
def fk():
    return mujoco_forward_kinematics(franka_spec().compile())


def small_targets(n: int, step_rad: float = 0.01) -> np.ndarray:
    """Joint targets drifting away from HOME by ``step_rad`` per row on every joint; gripper +1 (open)."""
    targets = np.zeros((n, 8))
    targets[:, :7] = HOME_Q_RAD + step_rad * np.arange(1, n + 1)[:, None] * np.linspace(1.0, -1.0, 7)
    targets[:, 7] = np.linspace(1.0, -1.0, n)
    return targets


def test_deltas_chain_back_to_the_forward_kinematics_of_each_target(fk) -> None:
    targets = small_targets(16)
    rows = joint_targets_to_ee_deltas(targets, HOME_Q_RAD, fk)
    assert rows.shape == (16, 7) and np.all(np.abs(rows[:, :6]) < 1.0)  # no clipping at these speeds
    pos, rot = fk(HOME_Q_RAD)
    for row, target in zip(rows, targets, strict=True):
        pos, rot = row_to_target(pos, rot, row)  # executed as every row is (formats.py)
        want_pos, want_rot = fk(target[:7])
        np.testing.assert_allclose(pos, want_pos, atol=1e-9)
        assert np.linalg.norm(orientation_error(want_rot, rot)) < 1e-9
    np.testing.assert_allclose(rows[:, 6], -targets[:, 7])  # RDT +1 open -> ours -1 open


def test_large_motions_are_clipped_and_bad_rows_refused(fk) -> None:
    rows = joint_targets_to_ee_deltas(small_targets(2, step_rad=0.5), HOME_Q_RAD, fk)
    assert np.max(np.abs(rows[:, :6])) == 1.0
    bad = small_targets(4)
    bad[2, 3] = np.nan
    with pytest.raises(PolicyError, match="non-finite RDT action at row 2, column 3"):
        joint_targets_to_ee_deltas(bad, HOME_Q_RAD, fk)
    with pytest.raises(PolicyError, match=r"shape \(horizon, 8\), got \(4, 7\)"):
        joint_targets_to_ee_deltas(np.zeros((4, 7)), HOME_Q_RAD, fk)


class FakeRDTModel:
    """RDT's ``RoboticDiffusionTransformerModel`` interface: records what ``step`` receives."""

    def __init__(self) -> None:
        self.encoded: list[str] = []
        self.calls: list[dict[str, Any]] = []

    def encode_instruction(self, text: str) -> np.ndarray:
        self.encoded.append(text)
        return np.full((1, 4, 8), len(self.encoded), dtype=np.float32)

    def step(self, proprio: Any, images: list[Any], text_embeds: Any) -> np.ndarray:
        self.calls.append({"proprio": np.array(proprio), "images": list(images), "text": text_embeds})
        out = np.zeros((1, RDT_CHUNK_ROWS, 8), dtype=np.float32)
        q = np.asarray(proprio)[0]
        out[0, :, :7] = q[:7] + 0.002 * np.arange(RDT_CHUNK_ROWS)[:, None]
        out[0, :, 7] = 1.0
        return out


def make_observation(q: np.ndarray | None, seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    obs = Observation(
        step=0,
        time_s=0.0,
        instruction="insert the peg",
        ee_pos_base_m=np.zeros(3),
        ee_rot_base=np.eye(3),
        gripper_opening_m=0.08,
        wrench_base_n=np.zeros(6),
        state=np.array([0.3, 0.0, 0.4, 0.0, 0.0, 0.0, 0.04, 0.04]),
        images={"overview": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)},
    )
    if q is not None:
        obs.joint_pos_rad = q  # what an env that provides joint positions sets
    return obs


def test_server_builds_rdt_inputs_like_the_maniskill_script() -> None:
    model = FakeRDTModel()
    policy = RDTServerPolicy(model)
    image = np.zeros((32, 32, 3), dtype=np.uint8)
    request = {
        "observation/exterior_image": image,
        "observation/exterior_image_prev": None,
        "observation/qpos": np.arange(8, dtype=np.float64),
        "prompt": "insert the peg",
    }
    reply = policy.infer(request)
    assert reply["actions"].shape == (16, 8) and reply["action_space"] == "joint_pos"
    np.testing.assert_allclose(reply["actions"][1, 0], 0.0 + 0.002 * 4)  # every 4th of 64 rows
    call = model.calls[-1]
    assert call["proprio"].shape == (1, 8)
    slots = call["images"]
    assert len(slots) == 6 and slots[0] is None and slots[3] is not None  # [prev, -, -, current, -, -]
    assert all(slots[i] is None for i in (1, 2, 4, 5)) and slots[3].size == (32, 32)
    policy.infer({**request, "observation/exterior_image_prev": image})
    assert model.calls[-1]["images"][0] is not None
    assert model.encoded == ["insert the peg"]  # embedding cached per prompt
    with pytest.raises(ValueError, match="qpos must have 8"):
        policy.infer({**request, "observation/qpos": np.zeros(9)})


def test_client_through_our_server(fk) -> None:
    model = FakeRDTModel()
    server_policy = RDTServerPolicy(model)
    with PolicyServer(server_policy, port=0, metadata=server_policy.metadata) as server:
        client = RDTClient(fk, port=server.port, **FAST)
        assert client.metadata["action_space"] == "joint_pos"
        client.reset(0)
        q = HOME_Q_RAD.copy()
        chunk = client.infer(make_observation(q, seed=1))
        assert chunk.actions.shape == (16, 7) and np.all(chunk.actions[:, 6] == -1.0)
        np.testing.assert_allclose(
            chunk.actions, joint_targets_to_ee_deltas(chunk.info["joint_targets_rad"], q, fk)
        )
        sent = model.calls[-1]
        np.testing.assert_allclose(sent["proprio"][0], [*q, 0.04])  # 7 joints + first finger
        assert sent["images"][0] is None
        client.infer(make_observation(q, seed=2))
        prev = np.asarray(model.calls[-1]["images"][0])
        np.testing.assert_array_equal(prev, make_observation(q, seed=1).images["overview"])  # window of 2
        client.reset(1)
        client.infer(make_observation(q, seed=3))
        assert model.calls[-1]["images"][0] is None  # a new episode starts a new window
        with pytest.raises(PolicyError, match="no joint_pos_rad"):
            client.infer(make_observation(None))
        client.close()
