"""Prompt templates for the VLM coach: load by name, read the version, render with a CoachInput.

Templates are text files shipped as package data in ``coach/prompts/<name>.txt``. The first line is a
version tag, ``# version: <tag>``; it is not sent to the model but is logged with every reply (see
``VLMCoach.last_prompt_versions``), so a result can always be traced to the exact prompt wording. A
changed prompt gets a new file and a new tag (``phase_v2.txt``); old files stay.

Placeholders are ``{name}`` with a name from ``PLACEHOLDERS``; every other brace is literal, so JSON
examples in a template need no escaping. What each placeholder becomes (vectors ``(x, y, z)`` in the
robot base frame):

============================  ========================================================================
``{instruction}``             the task instruction, verbatim
``{force_n}``                 force [N], e.g. ``[+1.20, -0.40, +12.30] (norm 12.37)``
``{torque_nm}``               torque [Nm], same layout
``{velocity_m_per_s}``        end-effector linear velocity [m/s], 3 decimals, with its norm
``{gripper}``                 ``closed`` or ``open``
``{commanded_motion_m}``      translation commanded over the last env step [m] and its primary axis
``{phase_list}``              ``Free_motion, Approaching, Contact, Retreat``
``{impedance_range}``         ``[300, 700] N/m``
``{phase}``                   the phase injected into the impedance prompt (two-step mode only)
============================  ========================================================================
"""

from __future__ import annotations

import functools
import importlib.resources
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from compliantvla.coach.base import PHASES, CoachInput, Phase

PLACEHOLDERS: frozenset[str] = frozenset(
    {
        "instruction",
        "force_n",
        "torque_nm",
        "velocity_m_per_s",
        "gripper",
        "commanded_motion_m",
        "phase_list",
        "impedance_range",
        "phase",
    }
)

_PLACEHOLDER_RE = re.compile(r"\{([a-z_][a-z0-9_]*)\}")
_VERSION_RE = re.compile(r"^#\s*version:\s*(\S+)\s*$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_]+$")
_PRIMARY_AXIS_MIN_M = 1e-4  # below this commanded translation per step, "no significant motion"


class PromptError(ValueError):
    """A template is missing, has no version tag, or uses an unknown placeholder."""


@dataclass(frozen=True)
class PromptTemplate:
    """One prompt: its name, version tag, body (without the version line) and placeholders."""

    name: str
    version: str
    text: str
    placeholders: frozenset[str]

    @classmethod
    def from_text(cls, name: str, raw: str) -> PromptTemplate:
        """Parse a template's file content: the version line, then the body."""
        first, _, body = raw.partition("\n")
        match = _VERSION_RE.match(first.strip())
        if match is None:
            raise PromptError(f"prompt {name!r}: first line must be '# version: <tag>', got {first!r}")
        used = frozenset(_PLACEHOLDER_RE.findall(body))
        unknown = used - PLACEHOLDERS
        if unknown:
            raise PromptError(
                f"prompt {name!r} uses unknown placeholders {sorted(unknown)}; known: {sorted(PLACEHOLDERS)}"
            )
        return cls(name=name, version=match.group(1), text=body.strip() + "\n", placeholders=used)

    def render(self, inp: CoachInput, phase: Phase | str | None = None) -> str:
        """The prompt text for one CoachInput; ``phase`` is required if the template uses ``{phase}``."""
        if "phase" in self.placeholders and phase is None:
            raise PromptError(f"prompt {self.name!r} needs a phase to render")
        values = prompt_fields(inp, phase)
        return _PLACEHOLDER_RE.sub(lambda m: values[m.group(1)], self.text)


def load_prompt(name_or_path: str | Path) -> PromptTemplate:
    """Load a template by name from the package (``"phase_v1"``) or from a ``.txt`` file path.

    Raises ``PromptError`` if it does not exist or is malformed.
    """
    text = str(name_or_path)
    if isinstance(name_or_path, Path) or text.endswith(".txt") or "/" in text or "\\" in text:
        path = Path(text)
        try:
            raw = path.read_text(encoding="utf-8")
        except OSError as err:
            raise PromptError(f"cannot read prompt file {path}: {err}") from err
        return PromptTemplate.from_text(path.stem, raw)
    return _load_packaged(text)


@functools.lru_cache(maxsize=32)
def _load_packaged(name: str) -> PromptTemplate:
    if not _NAME_RE.match(name):
        raise PromptError(f"invalid prompt name {name!r}")
    resource = importlib.resources.files("compliantvla.coach") / "prompts" / f"{name}.txt"
    try:
        raw = resource.read_text(encoding="utf-8")
    except (FileNotFoundError, OSError) as err:
        raise PromptError(f"no packaged prompt {name!r}; available: {list(available_prompts())}") from err
    return PromptTemplate.from_text(name, raw)


def prompt_version(name_or_path: str | Path) -> str:
    """The version tag of a template (its first line)."""
    return load_prompt(name_or_path).version


def available_prompts() -> tuple[str, ...]:
    """Names of the packaged templates, sorted."""
    folder = importlib.resources.files("compliantvla.coach") / "prompts"
    return tuple(sorted(p.name[: -len(".txt")] for p in folder.iterdir() if p.name.endswith(".txt")))


def prompt_fields(inp: CoachInput, phase: Phase | str | None = None) -> dict[str, str]:
    """The string each placeholder becomes for this input (see the module docstring)."""
    wrench = np.asarray(inp.wrench_base_n, dtype=np.float64).reshape(6)
    velocity = np.asarray(inp.ee_velocity_m_per_s, dtype=np.float64).reshape(3)
    commanded = np.asarray(inp.commanded_motion_m, dtype=np.float64).reshape(3)
    rng = inp.impedance_range
    return {
        "instruction": inp.instruction.strip(),
        "force_n": _vector(wrench[:3], 2),
        "torque_nm": _vector(wrench[3:], 2),
        "velocity_m_per_s": _vector(velocity, 3),
        "gripper": "closed" if inp.gripper_closed else "open",
        "commanded_motion_m": f"{_vector(commanded, 4, norm=False)} ({_primary_axis(commanded)})",
        "phase_list": ", ".join(p.value for p in PHASES),
        "impedance_range": f"[{rng.min_n_per_m:g}, {rng.max_n_per_m:g}] N/m",
        "phase": Phase(phase).value if phase is not None else "",
    }


def _vector(values: np.ndarray, decimals: int, *, norm: bool = True) -> str:
    body = "[" + ", ".join(f"{v:+.{decimals}f}" for v in values) + "]"
    if norm:
        body += f" (norm {float(np.linalg.norm(values)):.{decimals}f})"
    return body


def _primary_axis(commanded_m: np.ndarray) -> str:
    if not np.all(np.isfinite(commanded_m)) or float(np.linalg.norm(commanded_m)) < _PRIMARY_AXIS_MIN_M:
        return "no significant motion"
    axis = int(np.argmax(np.abs(commanded_m)))
    sign = "+" if commanded_m[axis] > 0 else "-"
    return f"primary axis {sign}{'xyz'[axis]}"
