"""Chunk execution: which action row runs at each env step, and when the next chunk is requested.

A VLA answers a chunk of H rows per query; the episode executes ``replan_steps`` of them open-loop,
then needs the next chunk. Two ways to get it:

- **synchronous** (policies that declare ``is_local = True``: the in-process stand-ins and replays;
  or ``lookahead_steps = 0``): at the chunk boundary, observe, call ``policy.infer`` and wait. The
  env loop waits for the policy (in simulation time stands still meanwhile); every such wait after
  the first chunk counts as a stall. This is exactly what
  openpi's and OpenVLA-OFT's example clients do, and what every earlier result was computed with.
- **prefetch** (network policies, the default for anything not declaring itself local): the request
  for chunk k+1 is sent from a background thread ``lookahead_steps`` env steps before chunk k's
  rows run out, with the observation of that moment. The env loop keeps executing chunk k's last
  rows meanwhile; at the boundary the reply is normally there already, so no env step waits on the
  network. Because ``lookahead`` rows of chunk k ran between that observation and the switch, the
  first ``lookahead`` rows of chunk k+1 (the motion it planned for time that has already passed)
  are skipped (``skip_elapsed_rows``), as in asynchronous chunk execution elsewhere (SmolVLA's
  async inference, Physical Intelligence's real-time chunking). The rows executed depend only on
  the configuration, not on the latency: a slow reply makes the loop wait (a *stall*, counted and
  timed), it never changes which rows run.

No stall needs ``latency + encode/decode < lookahead_steps * env step period``: at 20 Hz with
``replan_steps = lookahead_steps = 5`` that is 250 ms; a 300 ms server needs ``replan_steps`` >= 7
(OpenVLA-OFT's LIBERO setting executes 8). A chunk must be long enough for the skipped rows plus
the executed ones (H >= lookahead + replan); a shorter chunk runs what it has after the skip and
the next switch comes earlier.

Optional **blend** (``blend_steps`` > 0): over the first ``blend_steps`` rows after a switch, the
translation and rotation columns are a linear cross-fade from the rows chunk k would have executed
next to chunk k+1's rows, weight ``j / (blend_steps + 1)`` on the new chunk at row j = 1, 2, ...
(where chunk k has no more rows, the new chunk alone). The gripper column is taken from the new
chunk: a half-closed command means nothing.

Statistics per episode (:meth:`ChunkExecutor.summary`, merged into the episode record):
``policy_requests``, ``policy_latency_mean_s`` / ``_max_s`` (send -> reply, measured around
``policy.infer``), ``first_chunk_wait_s`` (before the first env step: not a stall),
``stall_steps`` (env steps that had to wait for a chunk), ``stall_wait_s`` (total time waited),
``stall_wait_max_s``, ``env_step_rate_hz`` (env steps per wall-clock second from the first action
on), ``chunking`` (``"sync"`` or ``"prefetch"``), ``lookahead_steps``, ``skipped_rows``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from compliantvla.formats import ActionChunk


@dataclass(frozen=True)
class ChunkingConfig:
    """How chunks are executed (see the module docstring).

    Attributes:
        replan_steps: env steps each chunk runs before the next one takes over.
        lookahead_steps: the next request goes out this many env steps before the current chunk's
            ``replan_steps`` run out; ``None``: ``replan_steps`` (request as soon as a chunk
            starts: the most latency tolerance, observations ``replan_steps`` old); 0: synchronous.
        blend_steps: rows over which the old chunk cross-fades into the new one (0: none).
        skip_elapsed_rows: skip the new chunk's rows for the env steps that ran since its
            observation (prefetch only).
        synchronous: force the synchronous path (``True``) or prefetch (``False``); ``None``:
            synchronous for policies with ``is_local = True`` or ``lookahead_steps == 0``.
        close_wait_s: at the end of an episode, how long to wait for a request still in flight
            (so the next episode's ``reset`` does not overlap it).
    """

    replan_steps: int = 5
    lookahead_steps: int | None = None
    blend_steps: int = 0
    skip_elapsed_rows: bool = True
    synchronous: bool | None = None
    close_wait_s: float = 30.0

    def __post_init__(self) -> None:
        if self.replan_steps < 1:
            raise ValueError(f"replan_steps must be >= 1, got {self.replan_steps}")
        if self.lookahead_steps is not None and self.lookahead_steps < 0:
            raise ValueError(f"lookahead_steps must be >= 0, got {self.lookahead_steps}")
        if self.blend_steps < 0:
            raise ValueError(f"blend_steps must be >= 0, got {self.blend_steps}")

    @property
    def lookahead(self) -> int:
        """The effective look-ahead in env steps (1 .. replan_steps; 0 = synchronous)."""
        if self.lookahead_steps is None:
            return self.replan_steps
        return min(self.lookahead_steps, self.replan_steps)


@dataclass
class _Stats:
    latencies_s: list[float] = field(default_factory=list)
    first_chunk_wait_s: float = 0.0
    stall_steps: int = 0
    stall_wait_s: float = 0.0
    stall_wait_max_s: float = 0.0
    skipped_rows: int = 0
    first_action_s: float | None = None


class ChunkExecutor:
    """Turns a policy's chunks into one action row per env step; see the module docstring.

    Use per episode::

        executor = ChunkExecutor(policy, ChunkingConfig(replan_steps=5))
        executor.start(seed)                         # policy.reset(seed)
        try:
            for step in range(max_steps):
                action = executor.next_action(lambda: env.observe())
                ...
        finally:
            executor.close()
        record.update(executor.summary(steps))

    Errors of ``policy.infer`` (``PolicyError`` for bad replies, dropped connections, NaN rows)
    are raised from ``next_action`` at the step that needed the chunk, so the rows already
    received still run first.
    """

    def __init__(self, policy: Any, config: ChunkingConfig | None = None) -> None:
        self.policy = policy
        self.config = config or ChunkingConfig()
        cfg = self.config
        if cfg.synchronous is None:
            self.synchronous = bool(getattr(policy, "is_local", False)) or cfg.lookahead == 0
        else:
            self.synchronous = bool(cfg.synchronous)
        self._pool: ThreadPoolExecutor | None = None
        self._reset_state()

    def _reset_state(self) -> None:
        self._chunk: np.ndarray | None = None
        self._start = 0  # first row of the current chunk that runs
        self._run_len = 0  # rows of the current chunk that run
        self._idx = 0  # rows of the current chunk already returned
        self._steps = 0
        self._pending: Future | None = None
        self._pending_step = 0
        self._blend_old: np.ndarray | None = None
        self._stats = _Stats()

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self, seed: int) -> None:
        """Reset the policy for an episode and the executor's state (errors propagate)."""
        self._reset_state()
        self.policy.reset(seed)
        if not self.synchronous and self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-prefetch")

    def close(self) -> None:
        """Wait (bounded) for a request still in flight, then stop the background thread."""
        pending, self._pending = self._pending, None
        if pending is not None:
            with contextlib.suppress(Exception):  # the episode is over; its error was reported or moot
                pending.result(timeout=self.config.close_wait_s)
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    # -- per env step -------------------------------------------------------------------------

    def _infer(self, obs: Any) -> tuple[np.ndarray, float]:
        start_s = time.perf_counter()
        chunk = self.policy.infer(obs)
        latency_s = time.perf_counter() - start_s
        if not isinstance(chunk, ActionChunk):
            chunk = ActionChunk(np.asarray(chunk))
        return chunk.actions, latency_s

    def next_action(self, observe: Callable[[], Any]) -> np.ndarray:
        """The action row for this env step. ``observe()`` is called (in this thread) when a
        request needs an observation."""
        action = self._next_sync(observe) if self.synchronous else self._next_prefetch(observe)
        if self._stats.first_action_s is None:
            self._stats.first_action_s = time.perf_counter()
        self._steps += 1
        return action

    def _next_sync(self, observe: Callable[[], Any]) -> np.ndarray:
        chunk = self._chunk
        if chunk is None or self._idx >= min(self.config.replan_steps, chunk.shape[0]):
            first = self._chunk is None
            chunk, latency_s = self._infer(observe())
            self._stats.latencies_s.append(latency_s)
            if first:
                self._stats.first_chunk_wait_s = latency_s
            else:  # the env loop waited for this chunk
                self._stats.stall_steps += 1
                self._stats.stall_wait_s += latency_s
                self._stats.stall_wait_max_s = max(self._stats.stall_wait_max_s, latency_s)
            self._keep_blend_rows(self._chunk, self._idx)
            self._chunk, self._idx = chunk, 0
        action = self._blended(chunk[self._idx])
        self._idx += 1
        return action

    def _keep_blend_rows(self, old: np.ndarray | None, old_next: int) -> None:
        """Remember the rows the old chunk would have executed next, for the cross-fade."""
        blend = self.config.blend_steps
        self._blend_old = old[old_next : old_next + blend] if (blend and old is not None) else None

    def _blended(self, action: np.ndarray) -> np.ndarray:
        old = self._blend_old
        if old is None or self._idx >= old.shape[0]:
            return action
        weight_new = (self._idx + 1) / (self.config.blend_steps + 1)
        out = action.copy()
        out[:6] = (1.0 - weight_new) * old[self._idx, :6] + weight_new * action[:6]
        return out

    def _set_chunk(self, chunk: np.ndarray, start: int) -> None:
        self._chunk = chunk
        self._start = start
        self._run_len = max(1, min(self.config.replan_steps, chunk.shape[0] - start))
        self._idx = 0

    def _submit(self, observe: Callable[[], Any]) -> None:
        assert self._pool is not None, "ChunkExecutor.start() was not called"
        self._pending = self._pool.submit(self._infer, observe())
        self._pending_step = self._steps

    def _switch(self, observe: Callable[[], Any]) -> None:
        if self._pending is None:  # defensive: only if no request went out for this boundary
            self._submit(observe)
        pending = self._pending
        assert pending is not None
        waited_s = 0.0
        if not pending.done():
            wait_start_s = time.perf_counter()
            with contextlib.suppress(Exception):  # errors are re-raised by result() below
                pending.exception()  # blocks until the reply (or the client's own timeout)
            waited_s = time.perf_counter() - wait_start_s
            self._stats.stall_steps += 1
            self._stats.stall_wait_s += waited_s
            self._stats.stall_wait_max_s = max(self._stats.stall_wait_max_s, waited_s)
        self._pending = None
        chunk, latency_s = pending.result()  # raises the policy's error, if any
        self._stats.latencies_s.append(latency_s)
        old, old_next = self._chunk, self._start + self._idx
        elapsed = self._steps - self._pending_step
        start = min(elapsed, chunk.shape[0] - 1) if self.config.skip_elapsed_rows else 0
        self._stats.skipped_rows += start
        self._set_chunk(chunk, start)
        self._keep_blend_rows(old, old_next)

    def _next_prefetch(self, observe: Callable[[], Any]) -> np.ndarray:
        if self._chunk is None:  # the first chunk: nothing to execute meanwhile
            chunk, latency_s = self._infer(observe())
            self._stats.latencies_s.append(latency_s)
            self._stats.first_chunk_wait_s = latency_s
            self._set_chunk(chunk, 0)
        elif self._idx >= self._run_len:
            self._switch(observe)
        if self._pending is None and self._run_len - self._idx <= self.config.lookahead:
            self._submit(observe)
        assert self._chunk is not None
        action = self._blended(self._chunk[self._start + self._idx])
        self._idx += 1
        return action

    # -- results ------------------------------------------------------------------------------

    def summary(self, steps: int | None = None) -> dict[str, Any]:
        """Per-episode latency and stall statistics (call right after the episode's last step)."""
        st = self._stats
        steps = self._steps if steps is None else steps
        loop_s = time.perf_counter() - st.first_action_s if st.first_action_s is not None else 0.0
        lat = st.latencies_s
        return {
            "chunking": "sync" if self.synchronous else "prefetch",
            "replan_steps": self.config.replan_steps,
            "lookahead_steps": 0 if self.synchronous else self.config.lookahead,
            "blend_steps": self.config.blend_steps,
            "policy_requests": len(lat),
            "policy_latency_mean_s": float(np.mean(lat)) if lat else None,
            "policy_latency_max_s": float(np.max(lat)) if lat else None,
            "first_chunk_wait_s": st.first_chunk_wait_s,
            "stall_steps": st.stall_steps,
            "stall_wait_s": st.stall_wait_s,
            "stall_wait_max_s": st.stall_wait_max_s,
            "skipped_rows": st.skipped_rows,
            "env_step_rate_hz": steps / loop_s if steps and loop_s > 0 else None,
        }
