"""Chunk execution: synchronous and prefetch paths, blend, stalls; a 200 ms server costs no env steps.

The latency test paces the env loop at real time (each env step takes at least its 50 ms control
period of wall-clock time, as on a robot): our simulator runs ~5x faster than real time, and
without pacing any server slower than the simulator would stall however early the request goes
out, so an unpaced rate comparison would only measure the simulator. With pacing, the comparison
is the one that matters on hardware: do env steps keep their period when the server needs 200 ms?
Beside the rate we check the direct measure: the time env steps spent waiting for a chunk.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.base import ActionChunk, PolicyError
from compliantvla.policies.chunking import ChunkExecutor, ChunkingConfig
from compliantvla.policies.openpi import OpenPIClient
from compliantvla.policies.replay import ReplayPolicy
from compliantvla.policies.server import PolicyServer

FAST = {"connect_tries": 3, "connect_backoff_s": 0.01, "connect_backoff_max_s": 0.02, "open_timeout_s": 2.0}


class CountingPolicy:
    """Chunk k has rows ``k * 100 + row`` in column 0; records the observation of each query."""

    name = "counting"

    def __init__(self, horizon: int = 10, delay_s: float = 0.0, fail_at: int | None = None, local=False):
        self.horizon, self.delay_s, self.fail_at = horizon, delay_s, fail_at
        self.is_local = local
        self.observed: list[Any] = []

    def reset(self, seed: int) -> None:
        self.observed = []

    def infer(self, obs: Any) -> ActionChunk:
        k = len(self.observed)
        self.observed.append(obs)
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail_at is not None and k >= self.fail_at:
            raise PolicyError(f"connection to policy server lost (query {k})")
        actions = np.zeros((self.horizon, 7))
        actions[:, 0] = (k * 100 + np.arange(self.horizon)) / 1000.0
        actions[:, 6] = 1.0 if k % 2 else -1.0
        return ActionChunk(actions)


def run_steps(policy: Any, cfg: ChunkingConfig, n: int) -> tuple[list[float], ChunkExecutor]:
    """Execute ``n`` steps; the observation is the step index. Returns column 0 (x1000) per step."""
    ex = ChunkExecutor(policy, cfg)
    ex.start(0)
    rows = []
    try:
        for step in range(n):
            rows.append(round(float(ex.next_action(lambda step=step: step)[0]) * 1000.0, 6))
    finally:
        ex.close()
    return rows, ex


def test_sync_path_executes_replan_rows_of_each_chunk_observed_at_the_boundary() -> None:
    policy = CountingPolicy(local=True)
    rows, ex = run_steps(policy, ChunkingConfig(replan_steps=4), 10)
    assert ex.synchronous
    assert rows == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201]
    assert policy.observed == [0, 4, 8]
    summary = ex.summary()
    assert summary["chunking"] == "sync" and summary["policy_requests"] == 3
    assert summary["stall_steps"] == 2  # every synchronous query after the first is a wait


def test_prefetch_requests_lookahead_steps_early_and_skips_elapsed_rows() -> None:
    policy = CountingPolicy()
    rows, ex = run_steps(policy, ChunkingConfig(replan_steps=4, lookahead_steps=2), 12)
    assert not ex.synchronous
    # chunk 0 observed at step 0; chunk 1 at step 2 (2 steps before chunk 0's 4 rows run out) and
    # its first 2 rows are skipped; chunk 2 observed 2 steps before chunk 1's 4 rows run out.
    assert policy.observed == [0, 2, 6, 10]
    assert rows == [0, 1, 2, 3, 102, 103, 104, 105, 202, 203, 204, 205]
    assert ex.summary()["skipped_rows"] == 4


def test_prefetch_default_lookahead_is_replan_steps() -> None:
    policy = CountingPolicy()
    rows, _ = run_steps(policy, ChunkingConfig(replan_steps=3), 9)
    assert policy.observed[:3] == [0, 0, 3]  # the next request goes out as soon as a chunk starts
    assert rows == [0, 1, 2, 103, 104, 105, 203, 204, 205]


def test_prefetch_rows_do_not_depend_on_latency_and_slow_replies_are_counted_as_stalls() -> None:
    cfg = ChunkingConfig(replan_steps=4, lookahead_steps=2)
    fast_rows, _ = run_steps(CountingPolicy(), cfg, 12)
    slow_rows, slow = run_steps(CountingPolicy(delay_s=0.03), cfg, 12)  # unpaced: replies arrive late
    assert slow_rows == fast_rows
    s = slow.summary()
    assert s["stall_steps"] == 2 and s["stall_wait_s"] > 0.03 and s["stall_wait_max_s"] <= s["stall_wait_s"]
    assert s["policy_latency_mean_s"] >= 0.03 and s["first_chunk_wait_s"] >= 0.03


def test_short_chunks_run_what_remains_after_the_skip() -> None:
    policy = CountingPolicy(horizon=5)
    rows, _ = run_steps(policy, ChunkingConfig(replan_steps=4, lookahead_steps=4), 7)
    # chunk 1 skips 4 rows of 5: one row left, then chunk 2 (observed when chunk 1 started)
    assert rows == [0, 1, 2, 3, 104, 201, 202]


def test_blend_cross_fades_translation_and_takes_the_new_gripper() -> None:
    policy = CountingPolicy()
    ex = ChunkExecutor(policy, ChunkingConfig(replan_steps=4, lookahead_steps=2, blend_steps=2))
    ex.start(0)
    actions = [ex.next_action(lambda: None) for _ in range(7)]
    ex.close()
    x = [round(a[0] * 1000.0, 6) for a in actions]
    # step 4: 1/3 of chunk 1's row 2 (102) + 2/3 of chunk 0's row 4 (4); step 5: 2/3 * 103 + 1/3 * 5
    assert x[:4] == [0, 1, 2, 3]
    assert x[4] == pytest.approx(4 * 2 / 3 + 102 / 3)
    assert x[5] == pytest.approx(5 / 3 + 103 * 2 / 3)
    assert x[6] == pytest.approx(104)
    assert actions[4][6] == 1.0  # chunk 1's gripper, not a mix


def test_blend_in_the_synchronous_path() -> None:
    policy = CountingPolicy(local=True)
    ex = ChunkExecutor(policy, ChunkingConfig(replan_steps=4, blend_steps=1))
    ex.start(0)
    x = [round(ex.next_action(lambda: None)[0] * 1000.0, 6) for _ in range(6)]
    ex.close()
    assert x[:4] == [0, 1, 2, 3] and x[4] == pytest.approx(4 / 2 + 100 / 2) and x[5] == pytest.approx(101)


def test_policy_error_surfaces_at_the_boundary_after_the_received_rows() -> None:
    policy = CountingPolicy(fail_at=2)
    ex = ChunkExecutor(policy, ChunkingConfig(replan_steps=4, lookahead_steps=2))
    ex.start(0)
    done = 0
    with pytest.raises(PolicyError, match="lost"):
        for _ in range(20):
            ex.next_action(lambda: None)
            done += 1
    ex.close()
    assert done == 8  # chunks 0 and 1 ran in full; chunk 2's failure ends the episode at step 8


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="replan_steps"):
        ChunkingConfig(replan_steps=0)
    with pytest.raises(ValueError, match="lookahead_steps"):
        ChunkingConfig(lookahead_steps=-1)
    assert ChunkingConfig(replan_steps=5, lookahead_steps=9).lookahead == 5
    assert ChunkExecutor(CountingPolicy(), ChunkingConfig(lookahead_steps=0)).synchronous


# --- real time: PolicyServer with 200 ms per request, paced env loop -----------------------------


class SlowPolicy:
    """Serves a ReplayPolicy, sleeping ``delay_s`` per request (the model's inference time)."""

    def __init__(self, inner: ReplayPolicy, delay_s: float) -> None:
        self.inner, self.delay_s, self.name = inner, delay_s, f"slow-{inner.name}"

    def infer(self, obs: Any) -> ActionChunk:
        time.sleep(self.delay_s)
        return self.inner.infer(obs)


class PacedEnv:
    """Delegates to an env; each env step lasts at least ``period_s`` of wall-clock time.

    The period runs from the end of one step to the end of the next, so time the loop spends
    waiting for a chunk is not hidden by catching up later.
    """

    def __init__(self, env: Any, period_s: float) -> None:
        self._env, self._period_s = env, period_s
        self._last_end_s: float | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int) -> Any:
        self._last_end_s = None
        return self._env.reset(seed)

    def _pace(self) -> None:
        now = time.perf_counter()
        if self._last_end_s is not None and now < self._last_end_s + self._period_s:
            time.sleep(self._last_end_s + self._period_s - now)
        self._last_end_s = time.perf_counter()

    def step_baseline(self, action: np.ndarray) -> np.ndarray:
        out = self._env.step_baseline(action)
        self._pace()
        return out

    def end_step(self) -> None:
        self._env.end_step()
        self._pace()


def state_only(obs: Any) -> dict[str, Any]:
    return {"observation/state": obs.state, "prompt": obs.instruction}


@pytest.fixture(scope="module")
def env():
    e = WipeBoard(render=False)
    yield e
    e.close()


def replay_chunks(n: int = 12, horizon: int = 16) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    chunks = []
    for _ in range(n):
        c = np.zeros((horizon, 7))
        c[:, :3] = rng.normal(0.0, 0.05, (horizon, 3))
        c[:, 6] = -1.0
        chunks.append(c)
    return chunks


def paced_episode(env: Any, delay_s: float, lookahead_steps: int, steps: int = 32) -> dict:
    policy = SlowPolicy(ReplayPolicy(replay_chunks()), delay_s)
    with PolicyServer(policy, port=0) as server:
        client = OpenPIClient(port=server.port, obs_adapter=state_only, **FAST)
        client.needs_images = False
        cfg = ProtocolConfig(max_env_steps=steps, replan_steps=8, lookahead_steps=lookahead_steps)
        record, trace, _ = run_episode(PacedEnv(env, 0.05), client, "adaptor", 0, None, cfg)
        client.close()
    assert record["outcome"] == "timeout", record["reason"]
    assert np.all(np.isfinite(trace["wrench_n"]))
    return record


def test_200ms_server_keeps_the_env_step_rate_and_no_step_waits(env) -> None:
    zero = paced_episode(env, 0.0, lookahead_steps=6)
    slow = paced_episode(env, 0.2, lookahead_steps=6)
    blocking = paced_episode(env, 0.2, lookahead_steps=0)  # synchronous: what prefetch avoids
    for rec in (zero, slow):
        assert rec["chunking"] == "prefetch" and rec["steps"] == 32
    print(
        f"\nenv step rate [Hz]: zero-latency {zero['env_step_rate_hz']:.2f}, 200 ms prefetch "
        f"{slow['env_step_rate_hz']:.2f}, 200 ms synchronous {blocking['env_step_rate_hz']:.2f}; "
        f"waited: {slow['stall_wait_s']:.3f} s vs {blocking['stall_wait_s']:.3f} s synchronous; "
        f"latency mean {slow['policy_latency_mean_s'] * 1000:.0f} ms"
    )
    assert slow["policy_latency_mean_s"] >= 0.2
    assert slow["stall_steps"] == 0 and slow["stall_wait_s"] == 0.0
    assert abs(slow["env_step_rate_hz"] - zero["env_step_rate_hz"]) <= 0.10 * zero["env_step_rate_hz"]
    # the same server without prefetch: each of the 3 later chunk boundaries waits ~200 ms
    assert blocking["chunking"] == "sync" and blocking["stall_steps"] == 3
    assert blocking["stall_wait_s"] >= 0.55
    assert blocking["env_step_rate_hz"] < 0.9 * zero["env_step_rate_hz"]
