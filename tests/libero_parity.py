"""Both sides of the LIBERO openpi parity check (``tests/test_libero.py``), one per process.

``python tests/libero_parity.py reference OUT.npz``: what openpi's own ``examples/libero/main.py``
builds, rewritten here from its published conventions: LIBERO's ``OffScreenRenderEnv`` at 256x256,
``env.seed(7)``, ``reset()`` + ``set_init_state(init_states[0])``, 10 settle steps of
``[0]*6 + [-1]``, then for each observation: both images ``[::-1, ::-1]``, then
``image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))`` (the real
``openpi_client``), state = ``robot0_eef_pos`` + ``_quat2axisangle(robot0_eef_quat)`` +
``robot0_gripper_qpos``, prompt = ``str(task.language)``.

``python tests/libero_parity.py ours OUT.npz``: our backend (``LiberoEnv(render=True)``) behind the
production path: ``make_policy(PolicySpec(kind="openpi"))`` sends each observation over openpi's
websocket protocol to a real ``PolicyServer`` (a thread of this process, a TCP socket between
them) whose policy records the decoded requests.

Both run the same action sequence (``ACTIONS``) and record the observation after the settle steps
and after every action. One rendering LIBERO env per process: a second one in the same process
gave corrupted images, and the test suite's own renderers must not be in the way either.
"""

from __future__ import annotations

import math
import sys

import numpy as np

TASK_ID = "T4"  # libero_goal #0
INIT_STATE = 0
SETTLE_STEPS = 10
RESOLUTION_PX = 256  # openpi's LIBERO_ENV_RESOLUTION
RESIZE_PX = 224
ENV_SEED = 7
DUMMY_ACTION = [0.0] * 6 + [-1.0]
# a short reach with the gripper closing at the end: observations in motion, not only at rest
ACTIONS = [[0.4, -0.2, -0.3, 0.0, 0.0, 0.1, -1.0]] * 4 + [[0.0, 0.3, 0.0, 0.1, 0.0, 0.0, 1.0]] * 2
KEYS = ("observation/image", "observation/wrist_image", "observation/state", "prompt")


def _quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """Copied from openpi's examples/libero/main.py (itself robosuite's)."""
    if quat[3] > 1.0:
        quat[3] = 1.0
    elif quat[3] < -1.0:
        quat[3] = -1.0
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def reference() -> list[dict]:
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv
    from openpi_client import image_tools

    from compliantvla.envs.libero import LIBERO_TASKS

    spec = LIBERO_TASKS[TASK_ID]
    suite = benchmark.get_benchmark_dict()[spec.suite]()
    task = suite.get_task(spec.index)
    init_states = suite.get_task_init_states(spec.index)
    bddl = f"{get_libero_path('bddl_files')}/{task.problem_folder}/{task.bddl_file}"
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=RESOLUTION_PX, camera_widths=RESOLUTION_PX)
    env.seed(ENV_SEED)
    env.reset()
    obs = env.set_init_state(init_states[INIT_STATE])
    for _ in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(DUMMY_ACTION)

    def element(obs: dict) -> dict:
        img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
        wrist_img = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
        img = image_tools.convert_to_uint8(image_tools.resize_with_pad(img, RESIZE_PX, RESIZE_PX))
        wrist_img = image_tools.convert_to_uint8(image_tools.resize_with_pad(wrist_img, RESIZE_PX, RESIZE_PX))
        return {
            "observation/image": img,
            "observation/wrist_image": wrist_img,
            "observation/state": np.concatenate(
                (obs["robot0_eef_pos"], _quat2axisangle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"])
            ),
            "prompt": str(task.language),
        }

    out = [element(obs)]
    for action in ACTIONS:
        obs, _, _, _ = env.step(action)
        out.append(element(obs))
    env.close()
    return out


class _Recorder:
    """The served policy: keeps every decoded request, answers a no-op chunk."""

    def __init__(self) -> None:
        self.requests: list[dict] = []

    def infer(self, request: dict) -> dict:
        self.requests.append(request)
        return {"actions": np.tile(np.array(DUMMY_ACTION), (10, 1))}


def ours() -> list[dict]:
    from compliantvla.envs.libero import LiberoEnv
    from compliantvla.policies.factory import PolicySpec, make_policy
    from compliantvla.policies.server import PolicyServer

    env = LiberoEnv(TASK_ID, render=True)
    recorder = _Recorder()
    with PolicyServer(recorder, port=0) as server:
        client = make_policy(PolicySpec(kind="openpi", port=server.port), TASK_ID, env=env)
        client.reset(INIT_STATE)
        env.reset(INIT_STATE)
        client.infer(env.observe(images=True))
        for action in ACTIONS:
            env.step_baseline(np.array(action))
            client.infer(env.observe(images=True))
        client.close()
    env.close()
    return recorder.requests


def save(elements: list[dict], path: str) -> None:
    arrays = {}
    for i, element in enumerate(elements):
        for key in KEYS:
            arrays[f"{i}|{key}"] = np.asarray(element[key])
    np.savez(path, **arrays)


def load(path: str) -> list[dict]:
    with np.load(path) as data:
        n = 1 + max(int(name.split("|")[0]) for name in data.files)
        return [{key: data[f"{i}|{key}"] for key in KEYS} for i in range(n)]


if __name__ == "__main__":
    side, out_path = sys.argv[1], sys.argv[2]
    save(reference() if side == "reference" else ours(), out_path)
