"""ReplayCoach: plays back the advice recorded in an earlier episode (``--coach replay``).

For debugging and for deterministic reruns without a VLM: run once with the VLM coach, then rerun
the same task and seed with the recorded advice, as often as needed, offline.

Where the advice comes from: every episode record of the adaptor stage has an ``advice_log``
(``coach.runner.AdviceLogEntry``: ``time_s``, ``received_s``, ``phase``, ``stiffness_n_per_m``,
``damping_ns_per_m``, ``reason``, ``source``, ``latency_s``; one entry per advice the runner
delivered). ``compliantvla run`` writes the record to ``episode.json``; ``compliantvla eval`` to
``results.json`` (one record per task, stage and seed). ``load_advice_log`` reads either (or a bare
JSON list of entries) and picks the episode by task and seed where the file holds several.

How it answers: by episode time. ``advise(inp)`` returns the latest recorded entry whose request time
``time_s`` is at or before ``inp.time_s`` (so a rerun with the same coach period asks at the same
times and gets the same answers, one env step after asking, as the runner delivers them). Before the
first recorded entry it raises ``ReplayError``, which the runner counts as a failure (the fallback
coach answers then, as it did in the recorded episode). The recorded latency is not re-enacted.

A recording with nothing to replay (an empty ``advice_log``, e.g. a baseline-stage or coach-less
episode) is a ``ReplayError`` when the coach is built, never a silent substitute: rerunning it would
otherwise be the fallback coach's episode under the replay coach's name.
"""

from __future__ import annotations

import bisect
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from compliantvla.coach.base import Advice, CoachInput
from compliantvla.files import json_error_place

TIME_TOLERANCE_S = 1e-6


class ReplayError(ValueError):
    """No recorded advice for the asked time, or the recording cannot be read."""


def _episodes(doc: Any) -> list[Mapping[str, Any]]:
    if isinstance(doc, Mapping) and isinstance(doc.get("episode"), Mapping):  # episode.json
        return [doc["episode"]]
    if isinstance(doc, Mapping) and isinstance(doc.get("episodes"), list):  # results.json
        return [e for e in doc["episodes"] if isinstance(e, Mapping)]
    if isinstance(doc, Mapping) and "advice_log" in doc:  # a bare episode record
        return [doc]
    return []


def load_advice_log(
    path: str | os.PathLike[str], task: str | None = None, seed: int | None = None
) -> list[dict[str, Any]]:
    """The recorded advice entries of one episode in ``path`` (episode.json, results.json or a list).

    A file with one recorded episode gives that one. With several, ``task`` and ``seed`` select one
    (adaptor stage); raises ``ReplayError`` if none or more than one matches.
    """
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:  # name the file and where its JSON breaks
        raise ReplayError(
            f"cannot read the advice recording {path}: invalid JSON at {json_error_place(err)}"
        ) from None
    except (OSError, UnicodeDecodeError) as err:
        raise ReplayError(f"cannot read the advice recording {path}: {err}") from err
    if isinstance(doc, list):
        if not doc:
            raise ReplayError(f"{path}: the advice recording is empty: nothing to replay")
        return list(doc)
    candidates = [e for e in _episodes(doc) if isinstance(e.get("advice_log"), list)]
    if len(candidates) > 1:  # a single recorded episode is used as it is, whatever task and seed
        candidates = [
            e
            for e in candidates
            if (task is None or e.get("task") == task)
            and (seed is None or e.get("seed") == seed)
            and e.get("stage", "adaptor") == "adaptor"
        ]
    if len(candidates) != 1:
        what = f"task {task!r}, seed {seed!r}" if task is not None or seed is not None else "any episode"
        raise ReplayError(
            f"{path}: {len(candidates)} recorded adaptor episodes with an advice_log match {what}; need one"
        )
    entries = list(candidates[0]["advice_log"])
    if not entries:
        episode = candidates[0]
        which = " ".join(str(episode[k]) for k in ("task", "stage") if k in episode)
        seed = f" seed {episode['seed']}" if "seed" in episode else ""
        raise ReplayError(
            f"{path}: the recorded episode{' ' + which if which else ''}{seed} has an empty advice_log: "
            "nothing to replay (record an adaptor-stage episode with a coach)"
        )
    return entries


class ReplayCoach:
    """A Coach that answers from a recorded advice log (see the module docstring)."""

    needs_images: bool = False
    deterministic: bool = True  # instant and in-process: eval may run it in lockstep

    def __init__(self, entries: Sequence[Mapping[str, Any]], name: str = "replay") -> None:
        if not entries:
            raise ReplayError("the advice recording is empty: nothing to replay")
        parsed = []
        for i, e in enumerate(entries):
            try:
                advice = Advice(
                    phase=e["phase"],
                    stiffness_n_per_m=e["stiffness_n_per_m"],
                    damping_ns_per_m=e["damping_ns_per_m"],
                    reason=str(e.get("reason", "")),
                    source=str(e.get("source", "")),
                    time_s=float(e["time_s"]),
                )
            except (KeyError, TypeError, ValueError) as err:
                raise ReplayError(f"advice entry {i} is invalid: {type(err).__name__}: {err}") from None
            parsed.append(advice)
        parsed.sort(key=lambda a: a.time_s)
        self._advice = parsed
        self._times_s = [a.time_s for a in parsed]
        sources = sorted({a.source for a in parsed if a.source})
        self.name = f"{name}:{'+'.join(sources)}" if sources else name

    @classmethod
    def from_file(
        cls, path: str | os.PathLike[str], task: str | None = None, seed: int | None = None
    ) -> ReplayCoach:
        """Load the advice of one recorded episode (see ``load_advice_log``)."""
        return cls(load_advice_log(path, task, seed))

    def __len__(self) -> int:
        return len(self._advice)

    def __bool__(self) -> bool:
        # a coach object is always "there": with only __len__, Python would call an empty one falsy,
        # and ``coach or RuleCoach()`` (adaptor.py) would swap in the rule coach without a word
        return True

    def advise(self, inp: CoachInput) -> Advice:
        """The latest recorded advice requested at or before ``inp.time_s``; raises ReplayError before it."""
        i = bisect.bisect_right(self._times_s, inp.time_s + TIME_TOLERANCE_S) - 1
        if i < 0:
            first = f"{self._times_s[0]:.3f} s" if self._times_s else "never (empty recording)"
            raise ReplayError(f"no recorded advice at {inp.time_s:.3f} s; the first was at {first}")
        a = self._advice[i]
        return Advice(
            phase=a.phase,
            stiffness_n_per_m=a.stiffness_n_per_m.copy(),
            damping_ns_per_m=a.damping_ns_per_m.copy(),
            reason=a.reason,
            source=f"replay:{a.source}" if a.source else "replay",
            time_s=inp.time_s,
        )
