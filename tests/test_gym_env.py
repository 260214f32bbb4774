"""The gymnasium env (gym_env.py): the README's example runs as written, stepping it is the
production episode loop, gymnasium's own checker accepts it, bad input is refused clearly."""

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import compliantvla
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.evaluation.runner import make_coach
from compliantvla.formats import ActionChunk, PolicyError
from compliantvla.tasks import UnknownTaskError

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_example_runs_as_written(capsys) -> None:
    text = README.read_text()
    block = re.search(r"<!-- gym-example -->\n```python\n(.*?)```", text, re.S)
    assert block, "README lost its gym example"
    scope: dict = {}
    exec(compile(block.group(1), "README.md:gym-example", "exec"), scope)
    info = scope["info"]
    # the descent reached the board: the coach saw the contact and lowered K along z
    assert info["phase"] == "Contact"
    assert info["stiffness_n_per_m"][2] < info["stiffness_n_per_m"][0]
    assert "Contact" in capsys.readouterr().out
    scope["env"].close()


class _Rows:
    """A policy of fixed rows, one per query (with replan_steps=1: one row per env step)."""

    name = "rows"

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows
        self.i = 0

    def reset(self, seed: int) -> None:
        self.i = 0

    def infer(self, obs) -> ActionChunk:
        row = self.rows[min(self.i, len(self.rows) - 1)]
        self.i += 1
        return ActionChunk(row[None, :])


@pytest.mark.parametrize("stage", ["baseline", "adaptor"])
def test_stepping_the_gym_env_is_the_episode_loop(stage: str) -> None:
    rng = np.random.default_rng(3)
    rows = np.clip(rng.normal(0.0, 0.2, (40, 7)) + np.array([0, 0, -0.35, 0, 0, 0, 1.0]), -1, 1)
    rows[:, 3:6] *= 0.1
    cfg = ProtocolConfig(replan_steps=1, lookahead_steps=0, max_env_steps=40)
    env = compliantvla.make("R2", stage=stage, coach="offline", config=cfg)
    _, info = env.reset(seed=5)
    for row in rows:
        _, _, terminated, truncated, info = env.step(row)
        if terminated or truncated:
            break
    gym_env_scene = env.unwrapped._env
    coach = make_coach("offline", "R2", 5) if stage == "adaptor" else None
    record, _, _ = run_episode(gym_env_scene, _Rows(rows), stage, 5, coach, cfg)
    env.close()
    assert info["steps"] == record["steps"]
    assert info["outcome"] == record["outcome"]
    assert info["peak_force_n"].tolist() == record["peak_force_n"]
    assert info["peak_force_physics_n"].tolist() == record["peak_force_physics_n"]
    assert info["force_violation_physics"] == record["force_violation_physics"]


def test_registered_ids_and_gymnasiums_checker() -> None:
    from gymnasium.utils.env_checker import check_env

    import compliantvla.gym_env  # noqa: F401  (registers the ids)

    ids = [i for i in gym.registry if i.startswith("compliantvla/")]
    assert "compliantvla/R2-adaptor-v0" in ids and "compliantvla/T4-baseline-v0" in ids
    env = gym.make("compliantvla/R1-baseline-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert info["stiffness_n_per_m"].tolist() == [2000.0] * 3  # the stiff baseline's gains
    env.close()


def test_bad_input_is_refused_with_a_reason() -> None:
    with pytest.raises(UnknownTaskError, match="R2"):
        compliantvla.make("R9")
    with pytest.raises(ValueError, match="stage"):
        compliantvla.make("R2", stage="fast")
    env = compliantvla.make("R2", stage="baseline")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(7))
    env.reset(seed=0)
    with pytest.raises(PolicyError, match="non-finite"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(PolicyError, match="shape"):
        env.step(np.zeros(6))
    env.step(np.zeros(7))  # nothing was lost: the episode goes on
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["T1", "T4"])
def test_every_backend_steps_through_the_gym_env(task: str) -> None:
    """ManiSkill (T1) and LIBERO (T4) behind the same env, both stages, with camera images."""
    for stage in ("baseline", "adaptor"):
        env = compliantvla.make(task, stage=stage, images=True)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert obs["wrist"].dtype == np.uint8 and obs["wrist"].ndim == 3
        for _ in range(3):
            obs, _, terminated, truncated, info = env.step(np.array([0, 0, -0.2, 0, 0, 0, -1.0]))
            assert not (terminated or truncated)
        assert info["steps"] == 3 and np.all(np.isfinite(obs["wrench"]))
        if stage == "adaptor":
            assert info["phase"] and np.all(info["stiffness_n_per_m"] > 0)
        env.close()
