"""Replay the action chunks a policy produced in an earlier run.

A :class:`ReplayPolicy` ignores its observations and answers the recorded chunks in order; after the
last one it raises :class:`PolicyError` ("replay exhausted"). ``reset`` rewinds to the first chunk,
so each episode replays the same recording. Served with ``compliantvla serve --policy replay:PATH``
each connection gets its own cursor (:meth:`ReplayPolicy.for_connection`) and runs through the file
once (the openpi protocol has no reset): one client never advances another's replay.

File formats (an ordered list of chunks; each chunk is (horizon, 7) in the action layout of
:mod:`compliantvla.policies.base`: ``[dx, dy, dz, drx, dry, drz, gripper]``, scaled units;
horizons may differ between chunks):

- JSON (``*.json``)::

      {"format": "compliantvla-replay", "version": 1,
       "meta": {"policy": "pi05_libero", "task_id": "T4", "seed": 0},
       "chunks": [[[dx, dy, dz, drx, dry, drz, gripper], ...], ...]}

  ``meta`` is free-form and optional; a bare top-level list of chunks is accepted too.
- NumPy (``*.npz``): arrays ``chunk_00000``, ``chunk_00001``, ... each (horizon, 7), and optionally
  ``meta_json``, a 0-d string array holding the meta dict as JSON. A single ``chunks`` array of
  shape (n_chunks, horizon, 7) is accepted too. Loaded with ``allow_pickle=False``.

Write either with :func:`save_replay`.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from compliantvla.files import json_error_place, read_json, read_npz
from compliantvla.formats import ActionChunk, PolicyError, validate_actions

REPLAY_FORMAT = "compliantvla-replay"
REPLAY_VERSION = 1


def _validated(chunks: Sequence[Any], source: str) -> list[np.ndarray]:
    out = []
    for index, chunk in enumerate(chunks):
        try:
            out.append(validate_actions(chunk))
        except (PolicyError, ValueError, TypeError) as exc:
            raise ValueError(f"{source}: chunk {index} is not a valid action chunk: {exc}") from exc
    if not out:
        raise ValueError(f"{source}: no chunks to replay")
    return out


def _read_npz(path: Path) -> tuple[list[Any], dict[str, Any]]:
    data = read_npz(path, "replay file")
    if "chunks" in data:
        raw: list[Any] = list(data["chunks"])
    else:
        try:
            names = sorted((name for name in data if name.startswith("chunk_")), key=lambda n: int(n[6:]))
        except ValueError as err:  # a member named chunk_<not a number>
            raise ValueError(f"replay file {path}: not a readable .npz ({err})") from None
        raw = [data[name] for name in names]
    meta: dict[str, Any] = {}
    if "meta_json" in data:
        try:
            meta = json.loads(str(data["meta_json"]))
        except json.JSONDecodeError as err:
            raise ValueError(
                f"replay file {path}: meta_json: invalid JSON at {json_error_place(err)}"
            ) from None
    return raw, meta


def load_replay(path: str | Path) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Read a replay file (``.json`` or ``.npz``): returns (chunks, meta).

    A file that cannot be read is a ``ValueError`` (``FileNotFoundError`` when missing) whose one
    line names the file and the problem: the CLI prints it as is, with exit code 2.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"replay file {path} does not exist")
    meta: dict[str, Any] = {}
    if path.suffix == ".npz":
        raw, meta = _read_npz(path)
    elif path.suffix == ".json":
        doc = read_json(path, "replay file")
        if isinstance(doc, dict):
            if doc.get("format", REPLAY_FORMAT) != REPLAY_FORMAT or not isinstance(doc.get("chunks"), list):
                raise ValueError(f"{path}: not a {REPLAY_FORMAT} file (needs a 'chunks' list)")
            meta = doc.get("meta") or {}
            raw = doc["chunks"]
        elif isinstance(doc, list):
            raw = doc
        else:
            raise ValueError(f"{path}: not a {REPLAY_FORMAT} file (needs a 'chunks' list)")
    else:
        raise ValueError(f"replay file must end in .json or .npz, got {path}")
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: the replay meta must be a JSON object, got {type(meta).__name__}")
    return _validated(raw, str(path)), meta


def save_replay(path: str | Path, chunks: Sequence[Any], meta: dict[str, Any] | None = None) -> Path:
    """Write chunks (each (horizon, 7)) to ``path``; the suffix (.json / .npz) picks the format."""
    path = Path(path)
    arrays = _validated(chunks, str(path))
    meta = dict(meta or {})
    if path.suffix == ".json":
        doc = {
            "format": REPLAY_FORMAT,
            "version": REPLAY_VERSION,
            "meta": meta,
            "chunks": [chunk.tolist() for chunk in arrays],
        }
        path.write_text(json.dumps(doc))
    elif path.suffix == ".npz":
        named = {f"chunk_{index:05d}": chunk for index, chunk in enumerate(arrays)}
        np.savez(path, meta_json=np.array(json.dumps(meta)), **named)
    else:
        raise ValueError(f"replay file must end in .json or .npz, got {path}")
    return path


class ReplayPolicy:
    """A Policy that answers recorded chunks in order, then raises PolicyError("replay exhausted")."""

    # in-process: executed synchronously by the chunk executor
    is_local: ClassVar[bool] = True

    def __init__(self, chunks: Sequence[Any], *, name: str = "replay", meta: dict[str, Any] | None = None):
        self.chunks = _validated(chunks, name)
        self.name = name
        self.meta = dict(meta or {})
        self._next = 0

    @classmethod
    def from_file(cls, path: str | Path) -> ReplayPolicy:
        """Load a ``.json`` or ``.npz`` replay file (see the module docstring)."""
        chunks, meta = load_replay(path)
        return cls(chunks, name=f"replay:{Path(path).name}", meta=meta)

    def for_connection(self) -> ReplayPolicy:
        """A copy with its own cursor at the first chunk, for one server connection.

        ``PolicyServer`` calls this per connection, so clients do not advance each other's replay.
        The chunk arrays are shared, not copied: nothing writes them (``infer`` answers copies).
        """
        fresh = copy.copy(self)
        fresh._next = 0
        return fresh

    @property
    def remaining(self) -> int:
        """Chunks not yet answered."""
        return len(self.chunks) - self._next

    def reset(self, seed: int) -> None:
        """Rewind to the first chunk (the seed is irrelevant to a recording)."""
        self._next = 0

    def infer(self, obs: Any) -> ActionChunk:
        """The next recorded chunk; ``obs`` is ignored."""
        if self._next >= len(self.chunks):
            raise PolicyError(f"replay exhausted: all {len(self.chunks)} recorded chunks were answered")
        index = self._next
        self._next += 1
        return ActionChunk(actions=self.chunks[index].copy(), info={"replay_index": index})
