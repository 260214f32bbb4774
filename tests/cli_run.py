"""Run the ``compliantvla`` CLI in a subprocess from the repository root (what a user types)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_cli(
    *args: str, env: dict[str, str] | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """``python -m compliantvla.cli ARGS`` with this environment plus ``env``; text output captured."""
    return subprocess.run(
        [sys.executable, "-m", "compliantvla.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
