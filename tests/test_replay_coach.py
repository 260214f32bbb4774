"""Recorded advice: the runner's advice_log, the replay coach, and coaches built in pool workers."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from compliantvla.cli import main
from compliantvla.coach.base import CoachInput, ImpedanceRange, Phase
from compliantvla.coach.factory import CoachSpec, build_coach
from compliantvla.coach.replay import ReplayCoach, ReplayError, load_advice_log
from compliantvla.coach.rules import RuleCoach
from compliantvla.coach.scenario import ScenarioCoach
from compliantvla.evaluation.runner import EvalConfig, load_trace, make_coach, run_eval


def _entry(t: float, k: float, phase: str = "Contact") -> dict:
    return {
        "time_s": t,
        "received_s": t + 0.05,
        "phase": phase,
        "stiffness_n_per_m": [k, k + 1, k + 2],
        "damping_ns_per_m": [0.15 * k] * 3,
        "reason": f"k={k}",
        "source": "vlm:test",
        "latency_s": 0.01,
    }


def _inp(t: float) -> CoachInput:
    return CoachInput(t, "wipe", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))


def test_replay_answers_by_episode_time():
    coach = ReplayCoach([_entry(1.0, 500.0), _entry(0.0, 400.0, "Free_motion"), _entry(0.5, 450.0)])
    assert len(coach) == 3 and coach.name == "replay:vlm:test" and not coach.needs_images
    a = coach.advise(_inp(0.7))
    assert a.phase is Phase.CONTACT and a.stiffness_n_per_m.tolist() == [450.0, 451.0, 452.0]
    assert a.source == "replay:vlm:test" and a.reason == "k=450.0" and a.time_s == 0.7
    assert coach.advise(_inp(0.0)).phase is Phase.FREE_MOTION
    assert coach.advise(_inp(0.5)).stiffness_n_per_m[0] == 450.0  # at the recorded time exactly
    assert coach.advise(_inp(99.0)).stiffness_n_per_m[0] == 500.0
    with pytest.raises(ReplayError, match="no recorded advice"):
        ReplayCoach([_entry(0.5, 450.0)]).advise(_inp(0.2))
    with pytest.raises(ReplayError, match="entry 0 is invalid"):
        ReplayCoach([{"time_s": 0.0, "phase": "Grasping", "stiffness_n_per_m": [1, 1, 1]}])


def test_load_advice_log_picks_the_episode(tmp_path: Path):
    results = {
        "episodes": [
            {"task": "R2", "stage": "adaptor", "seed": 0, "advice_log": [_entry(0.0, 400.0)]},
            {"task": "R2", "stage": "adaptor", "seed": 1, "advice_log": [_entry(0.0, 410.0)]},
            {"task": "R2", "stage": "baseline", "seed": 1},
            {"task": "R1", "stage": "adaptor", "seed": 1, "advice_log": [_entry(0.0, 420.0)]},
        ]
    }
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    assert load_advice_log(path, "R2", 1)[0]["stiffness_n_per_m"][0] == 410.0
    assert load_advice_log(path, "R1", 1)[0]["stiffness_n_per_m"][0] == 420.0
    with pytest.raises(ReplayError, match="0 recorded adaptor episodes"):
        load_advice_log(path, "R2", 7)
    with pytest.raises(ReplayError, match="2 recorded"):
        load_advice_log(path, None, 1)
    episode = tmp_path / "episode.json"
    episode.write_text(json.dumps({"meta": {}, "episode": results["episodes"][0]}))
    assert load_advice_log(episode, "R2", 5)[0]["stiffness_n_per_m"][0] == 400.0  # the only one
    with pytest.raises(ReplayError, match="cannot read"):
        load_advice_log(tmp_path / "missing.json")


def test_replay_reruns_an_episode_deterministically(tmp_path: Path):
    """Record an episode, replay its advice: the same advice at the same times, the same K trace."""
    common = ["--task", "R2", "--seed", "3", "--max-steps", "60", "--frames-every", "0"]
    assert main(["run", *common, "--coach", "rules", "--out", str(tmp_path / "rec")]) == 0
    recorded = json.loads((tmp_path / "rec" / "episode.json").read_text())["episode"]
    log = recorded["advice_log"]
    assert len(log) == recorded["coach_stats"]["replies"] >= 5
    assert {"time_s", "received_s", "phase", "stiffness_n_per_m", "damping_ns_per_m"} <= set(log[0])
    assert {"reason", "source", "latency_s"} <= set(log[0])
    replay_args = ["--coach", "replay", "--coach-replay", str(tmp_path / "rec" / "episode.json")]
    assert main(["run", *common, *replay_args, "--out", str(tmp_path / "rep")]) == 0
    replayed = json.loads((tmp_path / "rep" / "episode.json").read_text())["episode"]
    assert replayed["coach"] == "replay:offline-rules-v1"
    assert replayed["coach_stats"]["failures"] == {}
    for a, b in zip(log, replayed["advice_log"], strict=True):
        assert a["time_s"] == pytest.approx(b["time_s"]) and a["phase"] == b["phase"]
        assert a["stiffness_n_per_m"] == b["stiffness_n_per_m"]
    k_rec = load_trace(tmp_path / "rec" / "trace.npz")["stiffness_n_per_m"]
    k_rep = load_trace(tmp_path / "rep" / "trace.npz")["stiffness_n_per_m"]
    np.testing.assert_allclose(k_rep, k_rec, rtol=1e-6)


def test_coach_specs_are_plain_values_built_per_episode(tmp_path: Path):
    spec = CoachSpec(kind="openai", base_url="http://127.0.0.1:9/v1", model="m", api_key_env="NO_SUCH_VAR_X")
    assert pickle.loads(pickle.dumps(EvalConfig(coach=spec))).coach == spec
    assert spec.needs_images and "NO_SUCH_VAR_X" in json.dumps(spec.describe())
    assert type(make_coach("rules")) is RuleCoach
    assert type(make_coach("scenario")) is ScenarioCoach
    assert type(make_coach("offline")) is ScenarioCoach  # the default offline coach is v2
    assert make_coach(spec).name == "vlm:m"
    with pytest.raises(ValueError, match="--coach-replay"):
        CoachSpec(kind="replay")
    with pytest.raises(ValueError, match="unknown coach"):
        build_coach("gpt")


def test_replay_in_pool_workers_picks_each_seed(tmp_path: Path):
    """eval --coach replay with 2 workers: each worker builds its coach from the path, per seed."""
    episodes = [
        {"task": "R2", "stage": "adaptor", "seed": s, "advice_log": [_entry(0.0, 400.0 + 100 * s)]}
        for s in (0, 1)
    ]
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"episodes": episodes}))
    from compliantvla.evaluation.protocol import ProtocolConfig

    cfg = EvalConfig(
        tasks=("R2",),
        episodes=2,
        stages=("adaptor",),
        workers=2,
        coach=CoachSpec(kind="replay", replay_path=str(path)),
        protocol=ProtocolConfig(max_env_steps=12),
    )
    records = run_eval(cfg)
    assert [r["seed"] for r in records] == [0, 1]
    for r in records:
        assert r["coach"] == "replay:vlm:test"
        assert {tuple(e["stiffness_n_per_m"]) for e in r["advice_log"]} == {
            (400.0 + 100 * r["seed"], 401.0 + 100 * r["seed"], 402.0 + 100 * r["seed"])
        }


def test_nothing_to_replay_is_an_error_not_a_substitute(tmp_path: Path):
    """An empty recording fails where the coach is built; before, an empty ReplayCoach was falsy
    (``__len__`` 0), and the adaptor's ``coach or RuleCoach()`` ran the rule coach in its place."""
    with pytest.raises(ReplayError, match="nothing to replay"):
        ReplayCoach([])
    (tmp_path / "empty_list.json").write_text("[]")
    with pytest.raises(ReplayError, match=r"empty_list\.json: the advice recording is empty"):
        load_advice_log(tmp_path / "empty_list.json")
    episode = {"task": "R2", "stage": "adaptor", "seed": 3, "advice_log": []}
    (tmp_path / "episode.json").write_text(json.dumps({"episode": episode}))
    with pytest.raises(ReplayError, match="recorded episode R2 adaptor seed 3 has an empty advice_log"):
        build_coach(CoachSpec(kind="replay", replay_path=str(tmp_path / "episode.json")), "R2", 3)
    assert bool(ReplayCoach([_entry(0.0, 500.0)]))  # a coach object is never falsy


def test_broken_recording_names_file_line_and_column(tmp_path: Path):
    path = tmp_path / "episode.json"
    path.write_text('{"episode":\n  {"advice_log": [}}\n')
    with pytest.raises(ReplayError, match=r"episode\.json: invalid JSON at line 2 column 19"):
        load_advice_log(path)
