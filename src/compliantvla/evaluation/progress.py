"""The evaluation's progress line on stderr: episodes done, rate, elapsed time and ETA.

On a terminal one line is redrawn in place; without one (CI logs, a file) a full line is printed
at most every ``log_interval_s`` seconds, plus the first and the last, so a long run's log shows its
progress without one line per episode. stdout stays free for the results table.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO


def format_duration(seconds: float) -> str:
    """``H:MM:SS`` (``M:SS`` under an hour)."""
    s = max(0, round(seconds))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


@dataclass
class ProgressLine:
    """Counts finished episodes of ``total`` (``resumed`` of them done by an earlier run) and
    reports them on ``stream``.

    The ETA is the remaining episodes times the mean wall time per episode finished by this run
    (with N workers that mean already includes the parallelism).
    """

    total: int
    resumed: int = 0
    stream: TextIO = field(default_factory=lambda: sys.stderr)
    log_interval_s: float = 10.0
    clock: Callable[[], float] = time.monotonic
    label: str = "eval"

    def __post_init__(self) -> None:
        self.done = self.resumed
        self._t0 = self.clock()
        self._last_print = -float("inf")
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._drawn = False

    def line(self, last: str = "") -> str:
        """The progress text now (``last``: what the last episode was)."""
        elapsed = self.clock() - self._t0
        ran = self.done - self.resumed
        pct = 100.0 * self.done / self.total if self.total else 100.0
        parts = [f"{self.label} {self.done}/{self.total} ({pct:.0f}%)"]
        if self.resumed:
            parts[0] += f", {self.resumed} resumed"
        parts.append(f"elapsed {format_duration(elapsed)}")
        if ran > 0:
            per = elapsed / ran
            parts.append(f"{per:.1f} s/episode")
            parts.append(f"ETA {format_duration(per * (self.total - self.done))}")
        else:
            parts.append("ETA --:--")
        if last:
            parts.append(last)
        return " | ".join(parts)

    def start(self) -> None:
        """Show the line before the first episode ends (a long first episode is not silence)."""
        self._emit(self.line("starting"), force=True)

    def update(self, record: dict[str, Any] | None = None) -> None:
        """One more episode finished (its record names it in the line)."""
        self.done += 1
        last = ""
        if record is not None:
            r = record
            last = f"{r.get('task')} {r.get('stage')} seed {r.get('seed')}: {r.get('outcome')}"
        self._emit(self.line(last), force=self.done >= self.total)

    def close(self) -> None:
        """End the redrawn line (terminal) so what follows starts on its own line."""
        if self._tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

    def _emit(self, text: str, force: bool = False) -> None:
        now = self.clock()
        if self._tty:
            self.stream.write("\r" + text + "\x1b[K")
            self._drawn = True
        elif force or now - self._last_print >= self.log_interval_s:
            self.stream.write(text + "\n")
        else:
            return
        self._last_print = now
        self.stream.flush()
