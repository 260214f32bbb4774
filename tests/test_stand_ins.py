"""The scripted stand-ins' own behaviour (policies/scripted): what they command, in both stages."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.scripted.r1_push import PushBoxPolicy
from compliantvla.policies.scripted.registry import stand_in


def _yaw_mat(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _obs(box_xy, box_yaw: float, target_xy) -> SimpleNamespace:
    return SimpleNamespace(
        privileged={
            "box_pos": np.array([*box_xy, 0.05]),
            "box_rot": _yaw_mat(box_yaw),
            "box_half": np.array([0.06, 0.06, 0.05]),
            "target_xy": np.array(target_xy),
            "table_z": 0.0,
        },
        ee_rot_base=np.diag([1.0, -1.0, -1.0]),  # pointing down
    )


def test_r1_push_squares_to_the_face_and_leans_against_the_drift() -> None:
    """The fork turns square to the face it meets (the box's yaw, not the line's), and the push goal
    leans to the other side of the line than the box drifted (3x its lateral error, at most 3 cm):
    the pads' friction drags the box with the fork's sideways motion."""
    p = PushBoxPolicy()
    p.reset(0)
    p.plan(_obs((0.42, 0.0), 0.08, (0.60, 0.0)))  # first view: push line along +x, face at 0.08 rad
    fork_yaw = np.arctan2(p.home_rot[1, 0], p.home_rot[0, 0])
    assert fork_yaw == pytest.approx(0.08)  # the line's yaw is 0: the face's, not the line's
    for drift, lean in ((0.0, 0.0), (0.005, -0.015), (-0.005, 0.015), (0.02, -0.03)):
        push = p.plan(_obs((0.50, drift), 0.08, (0.60, 0.0)))[2]
        assert push.name == "push" and push.pos[1] == pytest.approx(lean), drift


@pytest.fixture(scope="module")
def r1_env():
    from compliantvla.envs.mujoco.r1_push import PushBox

    env = PushBox(render=False)
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 5, 9])
def test_r1_clean_push_keeps_the_box_on_its_line_under_the_stiff_baseline(r1_env, seed: int) -> None:
    """Tuning seeds whose box the unsteered push (fixed line) left 2.6-2.9 cm to the side of the
    target (baseline timeouts); steered, they succeed."""
    rec, _, _ = run_episode(r1_env, stand_in("R1", 0.0), "baseline", seed, None, ProtocolConfig())
    assert rec["outcome"] == "success", rec["reason"]
