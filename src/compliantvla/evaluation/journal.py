"""The durable record of an evaluation run: ``DIR/episodes.jsonl``, one line per finished episode.

Why a journal: an evaluation of the paper's size runs for hours. Each episode's record is appended
and ``fsync``-ed the moment it is known, so a crash (SIGKILL, OOM, power) loses at most the episodes
still running; ``results.json``, the tables, figures and the report are derived from this file, and
``eval --resume`` runs only the episodes it lacks.

File format (UTF-8, one JSON object per line, ``\\n``-terminated)::

    {"journal": "compliantvla-episodes", "version": 1, "config": {...}, "meta": {...}}   # line 1
    {"key": {"task", "stage", "policy", "coach", "severity", "seed"}, "record": {...}}    # per episode

``config`` holds every knob that changes what an episode does (protocol, adaptor, coach, policy):
``--resume`` refuses a run whose knobs differ, so the file never mixes two experiments. ``meta`` is
the ``results.json`` meta of the run that started the file. ``record`` is the episode record exactly
as ``results.json`` holds it (``metrics``' keys).

A crash in the middle of ``write`` leaves a *torn* last line (no newline, or not JSON): it is
reported, skipped, and (on resume) cut off before the next append, so its episode simply runs again.
A broken line anywhere else is not a crash artefact and is an error naming the line.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from compliantvla.evaluation.report import to_jsonable
from compliantvla.formats import STAGES

JOURNAL_FILE = "episodes.jsonl"
JOURNAL_KIND = "compliantvla-episodes"
JOURNAL_VERSION = 1


@dataclass(frozen=True, order=True)
class EpisodeKey:
    """What identifies one episode of an evaluation: the unit ``--resume`` skips or runs.

    ``policy`` and ``coach`` are the configured labels (``policy_label``; the coach kind, ``"none"``
    in the baseline stage), known before the episode runs, unlike the record's ``policy``/``coach``
    (the policy object's name, the coach that ended up driving the gains).
    """

    task: str
    stage: str
    policy: str
    coach: str
    severity: float
    seed: int

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeKey:
        return cls(
            task=str(data["task"]),
            stage=str(data["stage"]),
            policy=str(data["policy"]),
            coach=str(data["coach"]),
            severity=float(data["severity"]),
            seed=int(data["seed"]),
        )


@dataclass
class TornLine:
    """A last line a crash cut short: where it starts (byte offset), its number and length."""

    line_number: int
    offset_bytes: int
    length_bytes: int

    def message(self, path: Path) -> str:
        return (
            f"{path}: the last line (line {self.line_number}, {self.length_bytes} bytes) is torn "
            "(a crash mid-write); skipped, its episode runs again"
        )


@dataclass
class JournalContents:
    """What ``read_journal`` found: the header, the episodes in file order, a torn last line."""

    header: dict[str, Any] | None = None
    entries: list[tuple[EpisodeKey, dict[str, Any]]] = field(default_factory=list)
    torn: TornLine | None = None
    good_bytes: int = 0  # length of the intact prefix: where the next append goes

    @property
    def records(self) -> list[dict[str, Any]]:
        """The episode records; a key seen twice (a resumed run racing itself) counts once, last wins."""
        return list(self.by_key().values())

    def by_key(self) -> dict[EpisodeKey, dict[str, Any]]:
        return {key: rec for key, rec in self.entries}


def read_journal(path: str | os.PathLike[str]) -> JournalContents:
    """Read ``episodes.jsonl``. A torn last line is returned in ``torn`` (not raised).

    Raises ValueError (one line naming the file and line) for a broken line that is not the last,
    a first line that is not a journal header, or an episode line without ``key``/``record``.
    """
    p = Path(path)
    data = p.read_bytes()
    out = JournalContents()
    offset = 0
    lines = data.split(b"\n")
    # split leaves a final b"" after a trailing newline; anything else there lacks its newline
    for number, raw in enumerate(lines, start=1):
        is_last = number == len(lines)
        if is_last and raw == b"":
            break
        complete = not is_last  # every line but the last one split off ended in "\n"
        try:
            obj = json.loads(raw) if complete else None
        except ValueError:
            obj = None
        if obj is None or not isinstance(obj, dict):
            last_content_line = is_last or (number == len(lines) - 1 and lines[-1] == b"")
            if last_content_line:
                out.torn = TornLine(number, offset, len(raw) + (0 if is_last else 1))
                break
            raise ValueError(f"{p}: line {number} is not a JSON object (the file is damaged)")
        if number == 1:
            if obj.get("journal") != JOURNAL_KIND:
                raise ValueError(f"{p}: not a compliantvla episode journal (line 1 has no header)")
            if obj.get("version") != JOURNAL_VERSION:
                raise ValueError(f"{p}: journal version {obj.get('version')!r}, this reads {JOURNAL_VERSION}")
            out.header = obj
        else:
            if not isinstance(obj.get("key"), dict) or not isinstance(obj.get("record"), dict):
                raise ValueError(f"{p}: line {number} is not an episode line (needs 'key' and 'record')")
            try:
                key = EpisodeKey.from_dict(obj["key"])
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{p}: line {number}: bad episode key ({err})") from None
            out.entries.append((key, obj["record"]))
        offset += len(raw) + 1
        out.good_bytes = offset
    return out


def config_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted names of the knobs whose values differ between two nested config dicts."""
    if isinstance(old, dict) and isinstance(new, dict):
        diffs: list[str] = []
        for name in sorted(set(old) | set(new)):
            diffs += config_differences(old.get(name), new.get(name), f"{prefix}{name}.")
        return diffs
    return [] if old == new else [prefix.rstrip(".")]


class EpisodeJournal:
    """Appends episode records to ``episodes.jsonl``, each flushed and fsync-ed at once.

    Open it with ``start`` (a new run: the file is replaced) or ``resume`` (an existing file is
    checked against the run's knobs, a torn last line is cut off, and ``done`` holds its episodes).
    One writer per file: the evaluation's main process (pool workers hand records back to it).
    """

    def __init__(self, path: Path, contents: JournalContents) -> None:
        self.path = path
        self.contents = contents
        self._entries: dict[EpisodeKey, dict[str, Any]] = contents.by_key()
        self._file = open(path, "ab")  # noqa: SIM115  (held open for the whole run; close())

    @classmethod
    def start(cls, path: str | os.PathLike[str], config: Any, meta: Any) -> EpisodeJournal:
        """A fresh journal at ``path`` holding only the header (an old file there is replaced)."""
        p = Path(path)
        header = {"journal": JOURNAL_KIND, "version": JOURNAL_VERSION, "config": config, "meta": meta}
        line = _line(header)
        tmp = p.with_name(f".{p.name}.tmp")
        with open(tmp, "wb") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)  # never a moment without a header: a crash leaves the old or the new file
        return cls(p, JournalContents(header=json.loads(line), good_bytes=len(line)))

    @classmethod
    def resume(cls, path: str | os.PathLike[str], config: Any, meta: Any, warn: Any = None) -> EpisodeJournal:
        """Continue the journal at ``path`` (``start`` it when there is none or only a torn header).

        ``warn(message)`` is called once for a torn last line. Raises ValueError when the file was
        written with other knobs (the names of the first few that differ are in the message).
        """
        p = Path(path)
        if not p.exists():
            return cls.start(p, config, meta)
        contents = read_journal(p)
        if contents.torn is not None and warn is not None:
            warn(contents.torn.message(p))
        if contents.header is None:  # the crash came before the header was complete
            return cls.start(p, config, meta)
        new_config = json.loads(_line(config))
        diffs = config_differences(contents.header.get("config"), new_config)
        if diffs:
            shown = ", ".join(diffs[:4]) + (f" and {len(diffs) - 4} more" if len(diffs) > 4 else "")
            raise ValueError(
                f"--resume: {p} was written with other knobs ({shown} differ); "
                "resume with the same knobs, or start a new run in another --out folder"
            )
        if contents.torn is not None:
            with open(p, "r+b") as f:  # cut the torn fragment: the next line must start clean
                f.truncate(contents.good_bytes)
                f.flush()
                os.fsync(f.fileno())
            contents.torn = None
        return cls(p, contents)

    @property
    def done(self) -> frozenset[EpisodeKey]:
        """The episodes this journal holds (resumed ones and those appended since)."""
        return frozenset(self._entries)

    @property
    def records(self) -> list[dict[str, Any]]:
        """Every record in the journal, in the order first appended."""
        return list(self._entries.values())

    def append(self, key: EpisodeKey, record: Mapping[str, Any]) -> None:
        """Write one episode line and fsync it before returning (one ``write``: a crash tears at most
        this line)."""
        rec = to_jsonable(record)
        self._file.write(_line({"key": asdict(key), "record": rec}))
        self._file.flush()
        os.fsync(self._file.fileno())
        self._entries[key] = rec

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EpisodeJournal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _line(obj: Any) -> bytes:
    # compact, NaN-free (to_jsonable turns NaN into null), one line: json never emits a raw newline
    return (json.dumps(to_jsonable(obj), separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")


def sort_records(
    records: Iterable[dict[str, Any]], tasks: Iterable[str] = (), severities: Iterable[float] = ()
) -> list[dict[str, Any]]:
    """Records in the order an uninterrupted run writes them: severity, task (both in the order
    given, unknown ones after), seed, then baseline before adaptor."""
    task_order = {t: i for i, t in enumerate(tasks)}
    sev_order = {float(s): i for i, s in enumerate(severities)}

    def order(rec: dict[str, Any]) -> tuple:
        sev = rec.get("severity")
        sev_f = float(sev) if sev is not None else float("inf")
        stage = rec["stage"]
        return (
            sev_order.get(sev_f, len(sev_order)),
            sev_f,
            task_order.get(rec["task"], len(task_order)),
            str(rec["task"]),
            rec["seed"],
            STAGES.index(stage) if stage in STAGES else len(STAGES),
        )

    return sorted(records, key=order)
