"""Runs a coach off the control path: periodic, asynchronous, with timeouts and a fallback.

- A request is due every ``period_s`` of episode time (default 0.5 s, the paper's "every two action
  steps"); the input is built only then (so images are rendered only at the coach's rate).
- At most one request is in flight; each runs in its own daemon thread, so a stalled coach (a
  10 s HTTP stall) never blocks the caller. A request older than ``timeout_s`` of wall time is
  abandoned and counted; its late answer is dropped.
- Advice becomes visible at the first ``poll`` at least ``min_latency_s`` of episode time after it
  was requested (one env step by default). With a fast coach this makes runs reproducible.
- The last valid advice is kept with its age. When no valid advice is younger than ``grace_s``,
  the fallback coach (the offline rules, instant) answers instead and the fallback is counted.

``poll`` and ``maybe_request`` are called at env-step rate by the adaptor, never inside the tick.

Accounting (``CoachStats``, per episode, in the results as ``coach_stats``): requests, replies,
failures by kind (``failure_kind``: e.g. ``http_429``, ``timeout``, ``invalid_reply``), runner
timeouts, late replies dropped, polls served by the fallback, replies whose gains the coach had to
clamp into the range, latencies and tokens; the env steps driven by each advice source
(``steps_by_source``: ``coach``, ``stale_coach`` (the coach's last advice, older than
``stale_after_s``), ``fallback``) and a request still in flight when the episode ended
(``in_flight_at_end``, see ``finish``). Every accepted reply is also appended to
``CoachRunner.advice_log`` (``AdviceLogEntry``, one per delivered advice; the episode record's
``advice_log``, which ``coach.replay`` plays back).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from compliantvla.coach.base import Advice, Coach, CoachInput

# Where the advice that drove an env step came from (CoachStats.steps_by_source).
ADVICE_SOURCES = ("coach", "stale_coach", "fallback")


@dataclass
class CoachStats:
    """Per-episode coach accounting, written into the results."""

    requests: int = 0
    replies: int = 0
    failures: Counter = field(default_factory=Counter)
    timeouts: int = 0
    late_replies_dropped: int = 0
    fallback_polls: int = 0
    latencies_s: list[float] = field(default_factory=list)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    clamped_replies: int = 0
    steps_by_source: Counter = field(default_factory=Counter)  # env steps per ADVICE_SOURCES
    in_flight_at_end: int = 0  # requests neither answered nor timed out when the episode ended

    def as_dict(self) -> dict:
        lat = sorted(self.latencies_s)
        n_steps = sum(self.steps_by_source.values())
        return {
            "requests": self.requests,
            "replies": self.replies,
            "failures": dict(self.failures),
            "timeouts": self.timeouts,
            "late_replies_dropped": self.late_replies_dropped,
            "fallback_polls": self.fallback_polls,
            "latency_mean_s": sum(lat) / len(lat) if lat else None,
            "latency_p50_s": lat[len(lat) // 2] if lat else None,
            "latency_max_s": lat[-1] if lat else None,
            "prompt_tokens": self.prompt_tokens,
            "completion_tokens": self.completion_tokens,
            "clamped_replies": self.clamped_replies,
            "in_flight_at_end": self.in_flight_at_end,
            "steps_by_source": {k: int(self.steps_by_source[k]) for k in ADVICE_SOURCES},
            "share_by_source": {
                k: (self.steps_by_source[k] / n_steps if n_steps else 0.0) for k in ADVICE_SOURCES
            },
        }

    def driver(self) -> str:
        """The advice source that drove most env steps (``coach`` on a tie; ``fallback`` if none)."""
        coach_steps = self.steps_by_source["coach"] + self.steps_by_source["stale_coach"]
        return "coach" if coach_steps and coach_steps >= self.steps_by_source["fallback"] else "fallback"


@dataclass(frozen=True)
class AdviceLogEntry:
    """One advice the runner delivered. Times are episode (sim) time [s]; latency is wall time [s]."""

    time_s: float  # when the answered input was taken (the request time)
    received_s: float  # when the advice became visible to the adaptor
    phase: str
    stiffness_n_per_m: list[float]
    damping_ns_per_m: list[float]
    reason: str
    source: str
    latency_s: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


MAX_LOG_ENTRIES = 10_000  # bounds memory on very long runs; ~2 per second of episode time


def failure_kind(err: BaseException | None) -> str:
    """A short, stable name for why a request failed (the key in ``CoachStats.failures``).

    The ``openai`` exception that caused a ``CoachReplyError`` names transport failures
    (``http_<status>``, ``timeout``, ``connection``); reply failures are ``empty_reply``,
    ``invalid_json`` or ``invalid_reply``; anything else is the exception's class name.
    """
    if err is None:
        return "no_advice"
    cause = err.__cause__
    if cause is not None:
        status = getattr(cause, "status_code", None)
        if isinstance(status, int):
            return f"http_{status}"
        cause_name = type(cause).__name__
        if "Timeout" in cause_name:
            return "timeout"
        if "Connection" in cause_name:
            return "connection"
    if type(err).__name__ == "CoachReplyError":
        text = str(err)
        if "empty" in text:
            return "empty_reply"
        if "no JSON object" in text:
            return "invalid_json"
        if "time budget" in text:
            return "timeout"
        return "invalid_reply"
    return type(err).__name__


class _Request:
    def __init__(self, inp: CoachInput, sent_wall_s: float) -> None:
        self.inp = inp
        self.sent_wall_s = sent_wall_s
        self.done = threading.Event()
        self.advice: Advice | None = None
        self.error: BaseException | None = None
        self.usage: dict | None = None
        self.clamped = False


class CoachRunner:
    """Schedules a coach and serves its latest valid advice."""

    def __init__(
        self,
        coach: Coach,
        fallback: Coach | None = None,
        period_s: float = 0.5,
        timeout_s: float = 5.0,
        grace_s: float = 2.0,
        min_latency_s: float = 0.05,
        wall_clock: Callable[[], float] = time.monotonic,
        lockstep_s: float = 0.0,
        stale_after_s: float | None = None,
    ) -> None:
        self.coach = coach
        self.fallback = fallback
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.grace_s = grace_s
        self.min_latency_s = min_latency_s
        # advice older than this missed at least one scheduled refresh: "stale" (default 2 periods)
        self.stale_after_s = 2.0 * period_s if stale_after_s is None else stale_after_s
        self._wall = wall_clock
        # >0 only in simulation for coaches that declare ``deterministic = True`` (see ``poll``).
        self.lockstep_s = lockstep_s if getattr(coach, "deterministic", False) else 0.0
        self.reset()

    def reset(self, make_input: Callable[[], CoachInput] | None = None) -> None:
        """Start an episode: clear the stats and the advice; reset both coaches.

        With ``make_input``, a coach that has ``prepare(inp)`` does its one-off per-episode work
        now, synchronously (the scenario coach retrieves its scenario for the instruction), so the
        first reply is as fast as the others and offline runs stay reproducible.
        """
        self.stats = CoachStats()
        self.advice_log: list[AdviceLogEntry] = []
        self.latest: Advice | None = None
        self.latest_received_s: float | None = None
        self._pending: _Request | None = None
        self._next_due_s = 0.0
        for c in (self.coach, self.fallback):
            if c is not None and hasattr(c, "reset"):
                c.reset()
        prepare = getattr(self.coach, "prepare", None)
        if make_input is not None and callable(prepare):
            prepare(make_input())

    # --- scheduling -------------------------------------------------------------------------

    def due(self, time_s: float) -> bool:
        # The tolerance absorbs float time summed from env steps (0.05 * 10 = 0.49999...): without it
        # a query due at 0.5 s went out one env step late and the period drifted to 0.55 s.
        return self._pending is None and time_s >= self._next_due_s - 1e-6

    def maybe_request(self, time_s: float, make_input: Callable[[], CoachInput]) -> bool:
        """Start a request if one is due and none is in flight. Returns True if it started one."""
        if not self.due(time_s):
            return False
        inp = make_input()
        req = _Request(inp, self._wall())
        self._pending = req
        # The schedule is anchored (0, P, 2P, ...: every two action steps at P = 0.5 s), not re-based
        # on the request time; a request that was blocked by one in flight goes out at the next
        # grid point after now, never in a burst.
        nxt = self._next_due_s + self.period_s
        if nxt <= time_s + 1e-6:
            nxt += self.period_s * math.ceil((time_s + 1e-6 - nxt) / self.period_s)
        self._next_due_s = nxt
        self.stats.requests += 1
        threading.Thread(target=self._work, args=(req,), daemon=True, name="coach-request").start()
        return True

    def _work(self, req: _Request) -> None:
        try:
            with_info = getattr(self.coach, "advise_with_info", None)
            if with_info is not None:  # VLMCoach: this call's own info (safe if an old thread lingers)
                req.advice, info = with_info(req.inp)
                req.usage = dict(info.usage)
                req.clamped = bool(getattr(info, "clamped", False))
            else:
                req.advice = self.coach.advise(req.inp)
                usage = getattr(self.coach, "last_usage", None)
                req.usage = dict(usage) if isinstance(usage, dict) else None
            if req.advice is not None and not isinstance(req.advice, Advice):  # a user's coach
                bad, req.advice = type(req.advice).__name__, None
                raise TypeError(f"{getattr(self.coach, 'name', 'coach')}.advise returned {bad}, not Advice")
        except BaseException as err:  # any coach failure is data, never a crash of the run
            req.error = err
        finally:
            req.done.set()

    # --- collecting -------------------------------------------------------------------------

    def poll(self, time_s: float) -> None:
        """Collect a finished reply (if its minimum latency has passed) or time out a stale request."""
        req = self._pending
        if req is None:
            return
        if self.lockstep_s > 0 and time_s - req.inp.time_s >= self.min_latency_s - 1e-9:
            # Simulation only, instant in-process coaches (``deterministic = True``): give the worker
            # thread up to ``lockstep_s`` of wall time so a loaded machine delivers the advice at
            # the same episode time as an idle one. The sim is paused meanwhile, no tick is late.
            req.done.wait(self.lockstep_s)
        if req.done.is_set():
            if time_s - req.inp.time_s < self.min_latency_s - 1e-9:
                return
            self._pending = None
            latency = self._wall() - req.sent_wall_s
            if req.error is not None or req.advice is None:
                self.stats.failures[failure_kind(req.error)] += 1
                return
            advice = req.advice
            advice.latency_s = latency
            advice.time_s = req.inp.time_s
            self.stats.replies += 1
            self.stats.latencies_s.append(latency)
            if req.usage:
                self.stats.prompt_tokens += int(req.usage.get("prompt_tokens", 0) or 0)
                self.stats.completion_tokens += int(req.usage.get("completion_tokens", 0) or 0)
            self.stats.clamped_replies += int(req.clamped)
            self.latest = advice
            self.latest_received_s = time_s
            if len(self.advice_log) < MAX_LOG_ENTRIES:
                self.advice_log.append(
                    AdviceLogEntry(
                        time_s=float(advice.time_s),
                        received_s=float(time_s),
                        phase=advice.phase.value,
                        stiffness_n_per_m=[float(v) for v in advice.stiffness_n_per_m],
                        damping_ns_per_m=[float(v) for v in advice.damping_ns_per_m],
                        reason=advice.reason,
                        source=advice.source,
                        latency_s=float(latency),
                    )
                )
        elif self._wall() - req.sent_wall_s > self.timeout_s:
            self.stats.timeouts += 1
            self._pending = None  # abandoned: its thread may finish later; the answer is dropped

    def advice_age_s(self, time_s: float) -> float | None:
        return None if self.latest is None else time_s - self.latest.time_s

    def finish(self, time_s: float) -> None:
        """End the episode: collect a reply that is ready, count one still in flight and abandon it
        (its thread may finish later; the answer is dropped)."""
        if self._pending is not None:
            self.poll(time_s)
        if self._pending is not None:
            self.stats.in_flight_at_end += 1
            self._pending = None

    def current(self, time_s: float, make_input: Callable[[], CoachInput]) -> tuple[Advice | None, bool]:
        """The advice to use now and whether it is the fallback's; called once per env step, it
        counts the step in ``stats.steps_by_source``.

        Fallback when the latest valid advice is older than ``grace_s`` (or there is none yet and
        the first request has been outstanding longer than ``grace_s``). ``None`` (no advice yet, the
        first request within its grace): the caller keeps the advice it started from, the
        fallback's (``Adaptor.reset``), and the step counts as the fallback's.
        """
        age = self.advice_age_s(time_s)
        steps = self.stats.steps_by_source
        if age is not None and (age <= self.grace_s or self.fallback is None):
            steps["stale_coach" if age > self.stale_after_s + 1e-9 else "coach"] += 1
            return self.latest, False
        steps["fallback"] += 1
        if self.fallback is None or (age is None and time_s < self.grace_s):
            return None, False
        self.stats.fallback_polls += 1
        advice = self.fallback.advise(make_input())
        advice.source = f"fallback:{advice.source}"
        return advice, True
