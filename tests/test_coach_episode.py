"""End to end: R2 episodes with ``--coach openai`` against a fake OpenAI server in its own process.

The server (``tests/fake_openai_server.py``) runs as a separate process on 127.0.0.1 and answers
from a script. Checked here:

- a good episode completes; the coach sent two images and the instruction in every request; every
  advice arrived within one coach period of its request; the recorded K (``trace.npz``), divided
  by alpha, follows the advice through the 0.2 s gain filter (simulated here from the recorded
  ``advice_log``), also after the server changes its answer mid-episode;
- scripted bad replies (invalid JSON, NaN, 1e9 gains, HTTP 429 and 500, a stall past the timeout,
  a dropped connection) in one episode: it completes, no env step waits for the coach, and each is
  counted in ``results.json``'s ``coach_stats``;
- images are rendered only for coach requests, not at every env step.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("openai")

from compliantvla.adaptor import Adaptor
from compliantvla.cli import main
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.runner import load_trace
from compliantvla.impedance import FRANKA_GAIN_FILTER_PER_TICK
from fake_openai_server import Drop, Reply, Status, script_to_json, server_process

PERIOD_S = 0.5
ENV_STEP_S = 0.05
TICKS_PER_STEP = 50
PHASE_OK = Reply(json.dumps({"phase": "Free_motion", "reason": "scripted phase"}))
K_A = [800.0, 900.0, 700.0]
K_B = [450.0, 600.0, 350.0]


def _impedance(k: list[float], why: str) -> Reply:
    return Reply(json.dumps({"K": k, "reason": why}))


def _coach_flags(url: str, timeout_s: float) -> list[str]:
    return [
        "--coach",
        "openai",
        "--coach-base-url",
        url,
        "--coach-model",
        "fake-vlm",
        "--coach-api-key-env",
        "COMPLIANTVLA_TEST_NO_KEY",
        "--coach-timeout",
        str(timeout_s),
    ]


@pytest.fixture
def render_counter(monkeypatch: pytest.MonkeyPatch) -> list[tuple[float, float]]:
    """(episode time, wall seconds) of every camera render."""
    calls: list[tuple[float, float]] = []
    original = WipeBoard.render

    def counted(self: WipeBoard) -> dict:
        t0 = time.perf_counter()
        images = original(self)
        calls.append((self.robot_state().time_s, time.perf_counter() - t0))
        return images

    monkeypatch.setattr(WipeBoard, "render", counted)
    return calls


@pytest.fixture
def step_timer(monkeypatch: pytest.MonkeyPatch, render_counter: list) -> list[float]:
    """Wall time of every ``Adaptor.on_env_step`` call (where coach advice is collected), less the
    camera renders it triggers for a due request: rendering is the simulator's work, not waiting."""
    durations: list[float] = []
    original = Adaptor.on_env_step

    def timed(self: Adaptor, *args, **kwargs) -> None:
        n_before = len(render_counter)
        t0 = time.perf_counter()
        original(self, *args, **kwargs)
        rendering = sum(dt for _, dt in render_counter[n_before:])
        durations.append(time.perf_counter() - t0 - rendering)

    monkeypatch.setattr(Adaptor, "on_env_step", timed)
    return durations


def _expected_filtered_k(
    time_s: np.ndarray, advice_log: list[dict], k0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """K_filt at the end of every env step, from the delivered advice; and the coach K per step.

    Increases follow the 0.2 s filter; decreases take effect at once (AdaptorConfig.fast_gain_decrease).
    """
    received = np.array([e["received_s"] for e in advice_log])
    k_filt = k0.copy()
    out = np.zeros((len(time_s), 3))
    k_coach_per_step = np.zeros((len(time_s), 3))
    k_coach = k0.copy()
    for i in range(len(time_s)):
        start_s = time_s[i - 1] if i else 0.0  # on_env_step runs at the start of the step
        idx = np.nonzero(received <= start_s + 1e-9)[0]
        if idx.size:
            k_coach = np.asarray(advice_log[idx[-1]]["stiffness_n_per_m"])
        k_coach_per_step[i] = k_coach
        for _ in range(TICKS_PER_STEP):
            k_filt = k_filt + FRANKA_GAIN_FILTER_PER_TICK * (k_coach - k_filt)
            k_filt = np.where(k_coach < k_filt, k_coach, k_filt)
        out[i] = k_filt
    return out, k_coach_per_step


def test_r2_episode_follows_the_servers_advice(
    tmp_path: Path, step_timer: list[float], render_counter: list[tuple[float, float]]
) -> None:
    # first three impedance answers K_A, then K_B for the rest of the episode
    script = script_to_json(
        by_kind={"impedance": [_impedance(K_A, "first")] * 3},
        default={"phase": PHASE_OK, "impedance": _impedance(K_B, "second")},
    )
    out = tmp_path / "run"
    with server_process(script, tmp_path) as (url, request_log):
        rc = main(
            [
                # paced at wall time: the fake server's latency is then the same in episode time on
                # a loaded 2-core CI machine as on an idle one (the sim alone runs 2-5x real time)
                *(
                    "run",
                    "--task",
                    "R2",
                    "--seed",
                    "0",
                    "--max-steps",
                    "70",
                    "--frames-every",
                    "0",
                    "--realtime",
                ),
                *("--out", str(out), *_coach_flags(url, 2.0)),
            ]
        )
        requests = [json.loads(line) for line in request_log.read_text().splitlines()]
    assert rc == 0
    record = json.loads((out / "episode.json").read_text())["episode"]
    trace = load_trace(out / "trace.npz")
    stats = record["coach_stats"]
    log = record["advice_log"]
    assert record["outcome"] != "error" and record["steps"] == 70
    assert record["coach"] == "vlm:fake-vlm"
    assert stats["replies"] == len(log) >= 6 and stats["failures"] == {} and stats["fallback_polls"] == 0
    assert stats["prompt_tokens"] == 200 * stats["replies"]  # two requests of 100 tokens per advice

    # what the coach sent: two images, the instruction, the wrench, two-step prompts
    assert len(requests) == 2 * stats["requests"]
    assert all(r["images"] == 2 and r["model"] == "fake-vlm" for r in requests)
    assert all("wipe the whiteboard" in r["prompt"] and "norm" in r["prompt"] for r in requests)
    assert [r["kind"] for r in requests[:4]] == ["phase", "impedance", "phase", "impedance"]
    # images rendered for the requests (and once at reset for the seed advice), not per env step
    assert len(render_counter) <= stats["requests"] + 1

    # every advice is delivered within one coach period of its request, requests one period apart
    for entry in log:
        assert 0 < entry["received_s"] - entry["time_s"] <= PERIOD_S
        assert entry["source"] == "vlm:fake-vlm"
    request_times = np.array([e["time_s"] for e in log])
    assert np.all(np.diff(request_times) <= PERIOD_S + ENV_STEP_S + 1e-9)
    assert [e["stiffness_n_per_m"] for e in log[:3]] == [K_A] * 3
    assert all(e["stiffness_n_per_m"] == K_B for e in log[3:])

    # the gain filter follows the advice exactly (K_filt, before alpha and the tank), from the K_filt
    # before the first advice (the reset's fallback advice). An advice received during step i takes
    # effect at the start of step i + 1, so step `first` (the step it arrived in, possibly step 0
    # on a loaded machine) still ends on the pre-advice K.
    t = trace["time_s"]
    first = int(np.searchsorted(t, log[0]["received_s"] - 1e-9))
    k_filt = trace["filtered_stiffness_n_per_m"]
    expected, k_coach = _expected_filtered_k(t, log, k_filt[first])
    np.testing.assert_allclose(k_filt[first:], expected[first:], rtol=1e-6)
    # and the applied K is K_filt times alpha (times the arm's bandwidth scale out of contact:
    # M_eff / 7 kg, 1x-5x) wherever alpha held still over the step: K_final can only lag it (the
    # tank pays for a rise of alpha), so judged on most steps, not all
    alpha = trace["alpha"]
    m_ref = WipeBoard.task.reference_mass_kg
    scale = np.clip(trace["effective_mass_kg"][:, :3] / m_ref, 1.0, 5.0)
    scale[np.asarray(trace["in_contact"], bool)] = 1.0
    free = (alpha > 0.999) & np.vstack([np.ones((1, 3), bool), alpha[:-1] > 0.999])
    sel = free[first:]
    assert sel.mean() > 0.8  # mostly in free space in these 3.5 s
    ratio = trace["stiffness_n_per_m"][first:] / (alpha[first:] * scale[first:])
    assert np.all(trace["stiffness_n_per_m"] <= k_filt * alpha * scale * (1 + 1e-9) + 1e-6)
    assert np.mean(np.isclose(ratio[sel], k_filt[first:][sel], rtol=0.02)) > 0.9
    # and it reaches each advice: within 5 % of K_B one period plus three filter constants later
    switch_s = log[3]["received_s"]
    late = t >= switch_s + PERIOD_S + 0.6
    assert late.any()
    np.testing.assert_allclose(ratio[late[first:]][-1], K_B, rtol=0.05)
    assert np.all(k_coach[late] == K_B)

    # the coach never held up an env step
    assert max(step_timer) < 0.2


def test_bad_replies_are_counted_and_never_block(tmp_path: Path, step_timer: list[float]) -> None:
    nan_k = Reply('{"K": [400, NaN, 500], "reason": "nan"}')
    huge_k = _impedance([1e9, 1e9, 1e9], "huge")
    script = [
        PHASE_OK,
        Reply("phase = [Contact], K = lots"),  # invalid JSON in the impedance step
        PHASE_OK,
        nan_k,
        PHASE_OK,
        huge_k,  # valid after clamping: counted as clamped
        Status(429, "rate limited"),
        Status(500, "boom"),
        Reply(PHASE_OK.content, stall_s=1.5),  # past the 0.4 s timeout
        Drop(),
    ]
    server_script = script_to_json(
        script=script, default={"phase": PHASE_OK, "impedance": _impedance(K_B, "good")}
    )
    out = tmp_path / "eval"
    with server_process(server_script, tmp_path) as (url, _):
        t0 = time.perf_counter()
        rc = main(
            [
                *("eval", "--tasks", "R2", "--episodes", "1", "--stages", "adaptor", "--workers", "1"),
                # paced at wall time: the scripted replies (a 1.5 s stall among them) then span the
                # same part of the episode however fast the sim runs (compiled: ~4x real time)
                *("--max-steps", "130", "--realtime", "--no-plots", "--out", str(out)),
                *_coach_flags(url, 0.4),
            ]
        )
        wall_s = time.perf_counter() - t0
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    (record,) = results["episodes"]
    stats = record["coach_stats"]
    assert record["outcome"] != "error" and record["steps"] == 130
    failures = stats["failures"]
    assert failures.get("invalid_json") == 1, stats
    assert failures.get("invalid_reply") == 1, stats  # NaN
    assert failures.get("http_429") == 1 and failures.get("http_500") == 1, stats
    assert failures.get("connection") == 1, stats
    assert failures.get("timeout", 0) + stats["timeouts"] == 1, stats
    assert stats["clamped_replies"] == 1, stats
    assert stats["replies"] >= 3  # the good answers after the bad ones got through
    clamped = [e for e in record["advice_log"] if e["reason"].endswith("huge")]
    assert clamped and clamped[0]["stiffness_n_per_m"] == [1500.0] * 3  # R2's impedance range max
    assert results["meta"]["coach_config"]["base_url"] == url
    assert "COMPLIANTVLA_TEST_NO_KEY" in json.dumps(results["meta"])  # the variable's name, no key
    assert "advice_log" not in (out / "results.csv").read_text().splitlines()[0]
    assert max(step_timer) < 0.2  # the 1.5 s stall and the timeouts never held up a step
    assert wall_s < 20
