"""Reading the files users hand us (JSON, ``.npz``) with errors that name the file and the problem.

A ground-floor module (numpy and the standard library only), so policies/, evaluation/ and the CLI
share one reader: a truncated ``.npz`` or broken JSON is a ``ValueError`` of one line (the CLI
prints it and exits 2), never ``zipfile.BadZipFile``'s or ``json``'s bare traceback. A missing or
unreadable file stays an ``OSError`` with its name.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np


def read_json(path: str | os.PathLike[str], what: str = "JSON file") -> Any:
    """Parse a JSON file; a bad one is a ``ValueError``: ``"{what} {path}: invalid JSON at line L
    column C: ..."`` (or not UTF-8 text)."""
    p = Path(path)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{what} {p}: invalid JSON at {json_error_place(err)}") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{what} {p}: not UTF-8 text (byte {err.start}: {err.reason})") from None


def json_error_place(err: json.JSONDecodeError) -> str:
    """Where a JSON text breaks and why: ``"line L column C: msg"``."""
    return f"line {err.lineno} column {err.colno}: {err.msg}"


def read_npz(path: str | os.PathLike[str], what: str = "file") -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (``allow_pickle=False``), read now; a truncated or corrupt file is
    a ``ValueError`` naming the file and the problem."""
    p = Path(path)
    with open(p, "rb") as f:  # numpy reads a non-zip file as .npy or pickle: say what it is not
        head = f.read(4)
    if not head.startswith(b"PK"):
        raise ValueError(
            f"{what} {p}: not an .npz (no zip header: empty, cut at the start or another format)"
        )
    try:
        # the members are read inside the try: data cut mid-member (or flipped bytes: a CRC error)
        # fails only on read
        with np.load(p, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (zipfile.BadZipFile, zlib.error, EOFError) as err:
        raise ValueError(
            f"{what} {p}: not a readable .npz ({type(err).__name__}: {err}; truncated or corrupt?)"
        ) from None
    except ValueError as err:  # a member numpy would have to unpickle (object arrays), a bad header
        raise ValueError(f"{what} {p}: not a readable .npz ({err})") from None
