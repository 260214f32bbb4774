"""Run the ``compliantvla`` CLI in a subprocess from the repository root (what a user types)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_cli(
    *args: str, env: dict[str, str] | None = None, timeout: float = 120, without: Sequence[str] = ()
) -> subprocess.CompletedProcess:
    """``python -m compliantvla.cli ARGS`` with this environment plus ``env``; text output captured.

    ``without``: modules made unimportable first (a None entry in ``sys.modules``), as on a machine
    without that extra installed.
    """
    if without:
        blocked = "; ".join(f"sys.modules[{m!r}] = None" for m in without)
        code = f"import sys; {blocked}; from compliantvla.cli import main; sys.exit(main(sys.argv[1:]))"
        cmd = [sys.executable, "-c", code, *args]
    else:
        cmd = [sys.executable, "-m", "compliantvla.cli", *args]
    return subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
