"""Command-line flags and config files generated from the config dataclasses (issue 11, item 4).

Every scalar field of the configs ``eval`` and ``run`` build is a *knob* with one dotted key, the
same in a flag and in a config file:

==============  =============================================  ===================================
section         dataclass                                      example flag / file key
==============  =============================================  ===================================
``adaptor``     ``adaptor.AdaptorConfig`` (and its nested      ``--adaptor.alpha-min 0.2``
                ``limits``, ``controller``, ``motion``,        ``--adaptor.approach.gate proximity``
                ``approach``)                                  ``[adaptor.approach] gate = "..."``
``protocol``    ``evaluation.protocol.ProtocolConfig``         ``--protocol.hold-on-error-s 0.5``
                (its ``adaptor`` is the section above)
``coach``       ``coach.factory.CoachSpec``                    ``--coach.timeout-s 10``
``policy``      ``policies.factory.PolicySpec``                ``--policy.timeout-s 60``
==============  =============================================  ===================================

Flags are the field names with ``-`` for ``_`` (tyro's spelling, as openpi and ManiSkill use it);
file keys are the field names. tyro itself is not used: it owns the whole parser (the hand-written
flags, the subcommands and the one-line error rule of ``cli.py`` would all change) and prints its
errors as multi-line panels.

The hand-written flags (``--force-limit``, ``--coach-timeout``, ``--approach-limit`` ...) stay as
they are: each is a *shorthand* that sets one or more knobs (``SHORTHANDS``). Precedence, lowest
first: the dataclass defaults, the shorthands' defaults (``--coach-timeout`` 5 s also sets
``coach.timeout_s``; ``run --frames-every`` 10), the ``--config`` file, then the flags given. A
shorthand and a dotted flag that set one knob to different values are an error, not a silent
winner. Every bad key or value is a ``ConfigError`` (a ValueError: one line, exit 2, in ``cli``).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import functools
import inspect
import io
import json
import math
import re
import textwrap
import tokenize
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "SECTIONS",
    "SHORTHANDS",
    "ConfigError",
    "Configs",
    "Knob",
    "add_knob_args",
    "config_meta",
    "explicit_dests",
    "knobs",
    "load_config_file",
    "resolve",
    "unsupported_fields",
]


class ConfigError(ValueError):
    """A bad config key, value or file (``cli`` prints it as one line, exit 2)."""


# units from a field's name suffix, longest first (the code base names every unit this way)
_UNITS: tuple[tuple[str, str], ...] = (
    ("_nms_per_rad", "Nm s/rad"),
    ("_ns_per_m", "N s/m"),
    ("_nm_per_rad", "Nm/rad"),
    ("_nm_per_tick", "Nm per tick"),
    ("_n_per_m", "N/m"),
    ("_rad_per_s", "rad/s"),
    ("_m_per_s2", "m/s^2"),
    ("_m_per_s", "m/s"),
    ("_kg_m2", "kg m^2"),
    ("_per_tick", "per tick"),
    ("_steps", "env steps"),
    ("_nm", "Nm"),
    ("_rad", "rad"),
    ("_kg", "kg"),
    ("_hz", "Hz"),
    ("_px", "px"),
    ("_si", "SI units"),
    ("_n", "N"),
    ("_m", "m"),
    ("_s", "s"),
    ("_j", "J"),
)


def unit_of(name: str) -> str | None:
    """The unit a field's name ends in (``touch_force_n`` -> N), or None."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return None


def _sections() -> dict[str, type]:
    """Section name -> root dataclass (imported here: the CLI's startup imports them only once)."""
    from compliantvla.adaptor import AdaptorConfig
    from compliantvla.coach.factory import CoachSpec
    from compliantvla.evaluation.protocol import ProtocolConfig
    from compliantvla.policies.factory import PolicySpec

    return {"adaptor": AdaptorConfig, "protocol": ProtocolConfig, "coach": CoachSpec, "policy": PolicySpec}


SECTIONS: tuple[str, ...] = ("adaptor", "protocol", "coach", "policy")


def _choices() -> dict[str, tuple[str, ...]]:
    """Knobs with a fixed set of values (shown in --help, checked by argparse; the dataclasses'
    own checks cover config files)."""
    from compliantvla.coach.factory import COACH_KINDS
    from compliantvla.formats import (
        ALPHA_MODES,
        APPROACH_GATES,
        COACH_MODES,
        ORIENTATION_DAMPING_MODES,
        VIOLATION_RATES,
    )
    from compliantvla.policies.factory import POLICY_KINDS

    return {
        "adaptor.alpha_mode": ALPHA_MODES,
        "adaptor.orientation_damping": ORIENTATION_DAMPING_MODES,
        "adaptor.approach.gate": APPROACH_GATES,
        "protocol.violation_rate": VIOLATION_RATES,
        "coach.kind": COACH_KINDS,
        "coach.mode": COACH_MODES,
        "policy.kind": POLICY_KINDS,
    }


@dataclass(frozen=True)
class Knob:
    """One scalar config field as a flag and a file key."""

    key: str  # "adaptor.approach.gate": section, nested fields, field name
    kind: type  # bool, int, float, str or tuple
    optional: bool  # None is a value ("none" on the command line)
    default: Any
    note: str = ""  # the field's comment or docstring line
    item: type = float  # tuples: the element type
    length: int | None = None  # tuples: a fixed length, None for any
    choices: tuple[str, ...] | None = None

    @property
    def flag(self) -> str:
        return "--" + self.key.replace("_", "-")

    @property
    def group(self) -> str:
        return self.key.rpartition(".")[0]

    @property
    def name(self) -> str:
        return self.key.rpartition(".")[2]


# --------------------------------------------------------------------------------------------------
# Walking the dataclasses


def _leaf_type(hint: Any) -> dict[str, Any] | None:
    """Knob type fields for a type hint, or None when it is no scalar the CLI can spell."""
    optional = False
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1 or len(args) != 2:
            return None
        optional, hint = True, rest[0]
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint in (bool, int, float, str):
        return {"kind": hint, "optional": optional}
    if origin is typing.Literal and args and all(isinstance(a, str) for a in args):
        return {"kind": str, "optional": optional, "choices": tuple(args)}
    if origin is tuple and args:
        if len(args) == 2 and args[1] is Ellipsis and args[0] in (float, int):
            return {"kind": tuple, "optional": optional, "item": args[0], "length": None}
        if all(a is args[0] for a in args) and args[0] in (float, int):
            return {"kind": tuple, "optional": optional, "item": args[0], "length": len(args)}
    return None


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _walk(cls: type, prefix: str, roots: set[type], out: list[Knob], bad: list[str]) -> None:
    hints = typing.get_type_hints(cls)
    notes = _field_notes(cls)
    choices = _choices()
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        hint = hints[f.name]
        key = f"{prefix}.{f.name}"
        if dataclasses.is_dataclass(hint):
            if hint not in roots:  # ProtocolConfig.adaptor is the "adaptor" section itself
                _walk(hint, key, roots, out, bad)
            continue
        leaf = _leaf_type(hint)
        if leaf is None:
            bad.append(f"{key}: {hint}")
            continue
        if key in choices:
            leaf["choices"] = choices[key]
        out.append(Knob(key=key, default=_default(f), note=notes.get(f.name, ""), **leaf))


@functools.cache
def _catalogue() -> tuple[tuple[Knob, ...], tuple[str, ...]]:
    roots = _sections()
    out: list[Knob] = []
    bad: list[str] = []
    for name, cls in roots.items():
        _walk(cls, name, set(roots.values()), out, bad)
    return tuple(out), tuple(bad)


def knobs() -> dict[str, Knob]:
    """Every knob by dotted key, in the dataclasses' field order."""
    return {k.key: k for k in _catalogue()[0]}


def unsupported_fields() -> tuple[str, ...]:
    """Fields whose type no flag can spell (``key: type``); a test keeps this empty."""
    return _catalogue()[1]


@functools.cache
def _field_notes(cls: type) -> dict[str, str]:
    """Field name -> its comment in the class source (the comment lines right above it and the one
    after it), or its line in the docstring's ``Attributes:`` section. Best effort: {} without
    source."""
    notes: dict[str, str] = {}
    doc = inspect.getdoc(cls) or ""
    if "Attributes:" in doc:
        current = None
        for line in doc.split("Attributes:", 1)[1].splitlines():
            m = re.match(r"^ {4}(\w+): (.*)$", line)
            if m:
                current = m.group(1)
                notes[current] = m.group(2).strip()
            elif current and line.startswith(" " * 8):
                notes[current] += " " + line.strip()
            elif line.strip():
                current = None
    try:
        source = textwrap.dedent(inspect.getsource(cls))
        tree = ast.parse(source)
        comments: dict[int, tuple[str, bool]] = {}  # line -> (text, on a line of its own)
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                own = tok.line.strip().startswith("#")
                comments[tok.start[0]] = (tok.string.lstrip("#").strip(), own)
    except (OSError, TypeError, SyntaxError, tokenize.TokenError):
        return notes
    for node in tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else ():
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above: list[str] = []
        line = node.lineno - 1
        while line in comments and comments[line][1]:
            above.insert(0, comments[line][0])
            line -= 1
        after = comments.get(node.end_lineno or node.lineno)
        parts = [*above, *([after[0]] if after and not after[1] else [])]
        if parts:
            notes[node.target.id] = " ".join(parts)
    return notes


# --------------------------------------------------------------------------------------------------
# Values: from the command line (text) and from a file (TOML/JSON data)


def _show(value: Any) -> str:
    """A value as the command line spells it (help text, error messages)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, tuple | list):
        return ",".join(_show(v) for v in value)
    return str(value)


def _expected(knob: Knob) -> str:
    what = {bool: "true or false", int: "a whole number", float: "a finite number", str: "a string"}
    if knob.kind is tuple:
        n = f"{knob.length} " if knob.length else ""
        item = "whole numbers" if knob.item is int else "finite numbers"
        text = f"{n}comma-separated {item}" if knob.length != 1 else f"1 {item[:-1]}"
    else:
        text = what[knob.kind]
    return text + (" or none" if knob.optional else "")


def _number(knob_kind: type, value: Any) -> int | float:
    """``value`` (text or data) as an int or a finite float; ValueError otherwise."""
    if isinstance(value, bool):
        raise ValueError(value)
    if knob_kind is int:
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            return int(value.strip())
        raise ValueError(value)
    if isinstance(value, str | int | float):
        out = float(value)
        if math.isfinite(out):  # inf/NaN would not survive results.json (written as null)
            return out
    raise ValueError(value)


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def coerce(knob: Knob, value: Any, *, text: bool) -> Any:
    """``value`` as the knob's type: command-line text (``text``) or file data (bool, numbers,
    strings, lists, null). Raises ValueError saying what was expected."""
    if value is None and not text and knob.optional:
        return None
    if knob.optional and isinstance(value, str) and value.strip().lower() == "none":
        return None
    try:
        if knob.kind is bool:
            if isinstance(value, bool):
                return value
            if text and value.strip().lower() in _TRUE | _FALSE:
                return value.strip().lower() in _TRUE
            raise ValueError(value)
        if knob.kind in (int, float):
            return _number(knob.kind, value)
        if knob.kind is str:
            if not isinstance(value, str):
                raise ValueError(value)
            if knob.choices and value not in knob.choices:
                raise ValueError(value)
            return value
        items = value.split(",") if text else value
        if not isinstance(items, list | tuple):
            raise ValueError(value)
        out = tuple(_number(knob.item, v) for v in items)
        if not out or (knob.length is not None and len(out) != knob.length):
            raise ValueError(value)
        return out
    except (ValueError, TypeError, AttributeError):
        expected = _expected(knob)
        if knob.choices:
            expected = "one of " + ", ".join(knob.choices)
        if text:
            raise ValueError(f"expected {expected}, got {value!r}") from None
        try:
            shown = json.dumps(value)
        except TypeError:  # a TOML date or time
            shown = repr(value)
        raise ValueError(f"expected {expected}, got {shown}") from None


def _help(knob: Knob, default: Any, shorthands: Mapping[str, list[str]]) -> str:
    note = re.sub(r"``([^`]*)``", r"\1", knob.note).strip()
    parts = [note] if note else []
    unit = unit_of(knob.name)
    if unit:
        parts.append(f"[{unit}]")
    parts.append(f"(default: {_show(default)})")
    if knob.key in shorthands:
        parts.append(f"(also set by {', '.join(shorthands[knob.key])})")
    return " ".join(parts).replace("%", "%%")


def _metavar(knob: Knob) -> str | None:
    if knob.choices:
        return None  # argparse shows {a,b}
    if knob.kind is bool:
        return "{true,false}"
    if knob.kind is tuple:
        item = "N" if knob.item is int else "X"
        base = ",".join([item] * knob.length) if knob.length else f"{item},{item},..."
    else:
        base = {int: "INT", float: "FLOAT", str: "STR"}[knob.kind]
    return base + ("|none" if knob.optional else "")


def _arg_type(knob: Knob) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return coerce(knob, text, text=True)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    parse.__name__ = knob.kind.__name__  # argparse's fallback message names the type
    return parse


_GROUP_TITLES = {
    "adaptor": "AdaptorConfig (adaptor.py); a config file's [adaptor] table",
    "protocol": "ProtocolConfig (evaluation/protocol.py); [protocol]",
    "coach": "CoachSpec (coach/factory.py); [coach]",
    "policy": "PolicySpec (policies/factory.py); [policy]",
}


def add_knob_args(parser: argparse.ArgumentParser) -> None:
    """One ``--section.field`` flag per knob, in an argument group per (nested) dataclass.

    The flags default to argparse.SUPPRESS: a knob is on the namespace only when given, so the
    layers (defaults, file, shorthands) stay visible to ``resolve``."""
    shorthands: dict[str, list[str]] = {}
    defaults: dict[str, Any] = {}  # what a knob is when nothing sets it: a shorthand's default
    present = {a.dest for a in parser._actions}
    for s in SHORTHANDS:
        if s.dest in present:
            for key in s.keys:
                shorthands.setdefault(key, []).append(s.flag)
            defaults.update(s.apply(parser.get_default(s.dest)))
    groups: dict[str, Any] = {}  # group name -> argparse's argument group
    for knob in knobs().values():
        group = groups.get(knob.group)
        if group is None:
            cls = _class_of(knob.group)
            first = (inspect.getdoc(cls) or "").split("\n\n", 1)[0].replace("\n", " ")
            first = re.sub(r"``([^`]*)``", r"\1", first).replace("%", "%%")
            where = _GROUP_TITLES.get(knob.group, f"{cls.__name__}; [{knob.group}]")
            group = groups[knob.group] = parser.add_argument_group(knob.group, f"{where}. {first}")
        kw: dict[str, Any] = {
            "dest": knob.key,
            "default": argparse.SUPPRESS,
            "type": _arg_type(knob),
            "help": _help(knob, defaults.get(knob.key, knob.default), shorthands),
        }
        if knob.kind is bool:
            kw.update(nargs="?", const=True)
        if knob.choices:
            kw["choices"] = knob.choices
        else:
            kw["metavar"] = _metavar(knob)
        group.add_argument(knob.flag, **kw)


@functools.cache
def _class_of(group: str) -> type:
    """The dataclass a group names (``adaptor.approach`` -> ApproachConfig)."""
    section, *path = group.split(".")
    cls = _sections()[section]
    for name in path:
        cls = typing.get_type_hints(cls)[name]
    return cls


# --------------------------------------------------------------------------------------------------
# The hand-written flags as shorthands


def _approach(gate: str | None) -> dict[str, Any]:
    return {"adaptor.approach.enabled": gate is not None, "adaptor.approach.gate": gate or "command"}


def _policy(text: str) -> dict[str, Any]:
    """``--policy``'s spelling (PolicySpec.parse): a kind, ``replay:PATH`` or ``MODULE:FACTORY``."""
    kind, sep, rest = text.partition(":")
    if not sep:
        if text == "module":
            raise ConfigError("--policy module: give MODULE:FACTORY, e.g. mypkg.policies:make")
        return {"policy.kind": text}
    if kind == "replay":
        return {"policy.kind": "replay", "policy.replay_path": rest}
    return {"policy.kind": "module", "policy.factory": text}


@dataclass(frozen=True)
class Shorthand:
    """A hand-written flag (its argparse dest) and the knobs it sets."""

    dest: str
    flag: str
    keys: tuple[str, ...]
    values: Callable[[Any], dict[str, Any]] | None = None  # None: every key gets the flag's value

    def apply(self, value: Any) -> dict[str, Any]:
        return self.values(value) if self.values else dict.fromkeys(self.keys, value)


# In order: a later one wins where two set one knob (--policy replay:PATH over --policy-replay, as
# PolicySpec.parse has it).
SHORTHANDS: tuple[Shorthand, ...] = (
    Shorthand("force_limit", "--force-limit", ("protocol.force_limit_n", "adaptor.force_limit_n")),
    Shorthand("violation_rate", "--violation-rate", ("protocol.violation_rate",)),
    Shorthand("replan_steps", "--replan-steps", ("protocol.replan_steps",)),
    Shorthand("lookahead_steps", "--lookahead-steps", ("protocol.lookahead_steps",)),
    Shorthand("blend_steps", "--blend-steps", ("protocol.blend_steps",)),
    Shorthand("max_steps", "--max-steps", ("protocol.max_env_steps",)),
    Shorthand("frames_every", "--frames-every", ("protocol.frame_every_steps",)),
    Shorthand("realtime", "--realtime", ("protocol.realtime",)),
    Shorthand("impedance_range", "--impedance-range", ("protocol.impedance_range_n_per_m",)),
    Shorthand("coach_period", "--coach-period", ("adaptor.coach_period_s",)),
    Shorthand("coach_timeout", "--coach-timeout", ("adaptor.coach_timeout_s", "coach.timeout_s")),
    Shorthand("coach_grace", "--coach-grace", ("adaptor.coach_grace_s",)),
    Shorthand("motion_target", "--motion-target", ("adaptor.motion.enabled",)),
    Shorthand("feedforward", "--feedforward", ("adaptor.motion.feedforward",)),
    Shorthand(
        "approach_limit", "--approach-limit", ("adaptor.approach.enabled", "adaptor.approach.gate"), _approach
    ),
    Shorthand("coach", "--coach", ("coach.kind",)),
    Shorthand("coach_base_url", "--coach-base-url", ("coach.base_url",)),
    Shorthand("coach_model", "--coach-model", ("coach.model",)),
    Shorthand("coach_api_key_env", "--coach-api-key-env", ("coach.api_key_env",)),
    Shorthand("coach_mode", "--coach-mode", ("coach.mode",)),
    Shorthand("coach_replay", "--coach-replay", ("coach.replay_path",)),
    Shorthand("policy_host", "--policy-host", ("policy.host",)),
    Shorthand("policy_port", "--policy-port", ("policy.port",)),
    Shorthand("policy_api_key_env", "--policy-api-key-env", ("policy.api_key_env",)),
    Shorthand("policy_replay", "--policy-replay", ("policy.replay_path",)),
    Shorthand("policy_connect_tries", "--policy-connect-tries", ("policy.connect_tries",)),
    Shorthand("policy", "--policy", ("policy.kind", "policy.replay_path", "policy.factory"), _policy),
)


_UNSET = object()


def explicit_dests(parser: argparse.ArgumentParser, argv: list[str]) -> set[str]:
    """The dests the user gave in ``argv`` (one subcommand's arguments), defaults or not.

    argparse fills a default only where the namespace lacks the attribute, so a namespace of
    sentinels keeps every flag that was not given at the sentinel."""
    dests = [a.dest for a in parser._actions if a.dest != argparse.SUPPRESS]
    ns = argparse.Namespace(**dict.fromkeys(dests, _UNSET))
    parser.parse_known_args(argv, ns)
    return {dest for dest in dests if getattr(ns, dest) is not _UNSET}


# --------------------------------------------------------------------------------------------------
# Config files


def _flatten(data: Mapping[str, Any], prefix: str, path: str, out: dict[str, Any]) -> None:
    table = knobs()
    groups = {k.group for k in table.values()} | {k.split(".")[0] for k in table}
    for raw, value in data.items():
        key = f"{prefix}{str(raw).replace('-', '_')}"
        if key in table:
            try:
                out[key] = coerce(table[key], value, text=False)
            except ValueError as err:
                raise ConfigError(f"--config {path}: {key}: {err}") from None
        elif key in groups:
            if not isinstance(value, Mapping):
                raise ConfigError(f"--config {path}: {key} is a table ([{key}]), got {json.dumps(value)}")
            _flatten(value, key + ".", path, out)
        else:
            # suggest among the keys of the same table (a shared "adaptor." prefix says nothing)
            parent, _, name = key.rpartition(".")
            siblings = [k.rpartition(".")[2] for k in [*table, *groups] if k.rpartition(".")[0] == parent]
            close = difflib.get_close_matches(name, siblings, n=3, cutoff=0.6)
            if close:
                hint = "did you mean " + " or ".join(f"{prefix}{c}" for c in close) + "?"
            elif prefix:
                hint = f"[{parent}] takes {', '.join(siblings)}"
            else:
                hint = f"the tables are {', '.join(SECTIONS)}"
            raise ConfigError(f"--config {path}: unknown key {key!r}; {hint}")


def load_config_file(path: str) -> dict[str, Any]:
    """The knobs a config file sets, by dotted key, checked against their types.

    TOML (tomllib) unless the name ends in .json. A JSON file that holds ``meta.config`` (a
    results.json or episode.json) gives that: a run's effective config, read back."""
    file = Path(path)
    if not file.is_file():
        what = "is a folder, not a file" if file.is_dir() else "no such file"
        raise ConfigError(f"--config {path}: {what}")
    try:
        text = file.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"--config {path}: not a text file (TOML or JSON)") from None
    if file.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ConfigError(
                f"--config {path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
            ) from None
        if isinstance(data, dict) and isinstance(data.get("meta"), dict):
            if "config" not in data["meta"]:
                raise ConfigError(f"--config {path}: its meta holds no 'config' (an older results file)")
            data = data["meta"]["config"]
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"--config {path}: invalid TOML: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"--config {path}: expected tables ({', '.join(SECTIONS)}), got {type(data).__name__}"
        )
    out: dict[str, Any] = {}
    _flatten(data, "", path, out)
    return out


# --------------------------------------------------------------------------------------------------
# Resolving: defaults, file, flags -> the config objects


@dataclass(frozen=True)
class Configs:
    """The effective configs of one ``eval``/``run``: what it runs with and what its results record."""

    protocol: Any  # ProtocolConfig; .adaptor is the AdaptorConfig
    coach: Any  # CoachSpec
    policy: Any  # PolicySpec
    # knob -> who set it ("--force-limit", "--adaptor.alpha-min", "cfg.toml"); defaults absent
    sources: Mapping[str, str] = field(default_factory=dict, compare=False)

    @property
    def adaptor(self) -> Any:
        return self.protocol.adaptor


def resolve(args: argparse.Namespace, explicit: set[str]) -> Configs:
    """The configs from the namespace of ``eval``/``run`` (``explicit``: the dests given).

    Raises ConfigError (one line) for a bad file, conflicting flags or a value a dataclass
    refuses, naming where the value came from."""
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for s in SHORTHANDS:  # 1. the shorthands' defaults (where a subcommand has the flag)
        if s.dest not in explicit and hasattr(args, s.dest):
            values.update(s.apply(getattr(args, s.dest)))
    path = getattr(args, "config", None)
    if path:  # 2. the file
        from_file = load_config_file(path)
        values.update(from_file)
        sources.update(dict.fromkeys(from_file, f"{path}"))
    given: dict[str, tuple[Any, str, str]] = {}  # 3. the flags given: (value, flag, as typed)
    for s in SHORTHANDS:
        if s.dest in explicit:
            raw = getattr(args, s.dest)
            typed = s.flag if raw is True else f"{s.flag} {_show(raw)}"  # store_true flags: bare
            for key, value in s.apply(raw).items():
                given[key] = (value, s.flag, typed)
    table = knobs()
    for key in table:
        if key in explicit:
            value = getattr(args, key)
            typed = f"{table[key].flag} {_show(value)}"
            if key in given and given[key][0] != value:
                raise ConfigError(f"{given[key][2]} and {typed} set {key} differently; give one of them")
            given[key] = (value, table[key].flag, typed)
    for key, (value, flag, _) in given.items():
        values[key] = value
        sources[key] = flag
    return _build(values, sources)


def _build(values: dict[str, Any], sources: dict[str, str]) -> Configs:
    force = values.get("protocol.force_limit_n", knobs()["protocol.force_limit_n"].default)
    if not force > 0:
        who = sources.get("protocol.force_limit_n", "")
        who = who if who.startswith("--") else f"{who}: protocol.force_limit_n".lstrip(": ")
        raise ConfigError(f"{who} must be > 0 N, got {force:g}")
    roots = _sections()
    built = {name: _construct(name, cls, values, sources, roots) for name, cls in roots.items()}
    protocol = built["protocol"]
    protocol = dataclasses.replace(protocol, adaptor=built["adaptor"])
    from compliantvla.policies.chunking import ChunkingConfig

    try:  # the chunk knobs are checked here, once, not in every worker
        ChunkingConfig(
            replan_steps=protocol.replan_steps,
            lookahead_steps=protocol.lookahead_steps,
            blend_steps=protocol.blend_steps,
        )
    except ValueError as err:
        raise ConfigError(f"{err}{_set_by('protocol', sources)}") from None
    return Configs(protocol=protocol, coach=built["coach"], policy=built["policy"], sources=sources)


def _set_by(prefix: str, sources: Mapping[str, str]) -> str:
    """`` (set by ...)`` naming the file and dotted flags behind a section's values; "" when only
    hand-written flags set it (their messages name them already, as before)."""
    who = sorted({src for key, src in sources.items() if key.startswith(prefix + ".")})
    new = [w for w in who if "." in w or not w.startswith("--")]  # a file, a --section.field flag
    return f" (set by {', '.join(who)})" if new else ""


def _construct(prefix: str, cls: type, values: dict, sources: dict, roots: dict[str, type]) -> Any:
    hints = typing.get_type_hints(cls)
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        key = f"{prefix}.{f.name}"
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            if hint not in roots.values():
                kw[f.name] = _construct(key, hint, values, sources, roots)
        elif key in values:
            kw[f.name] = values[key]
    try:
        return cls(**kw)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{err}{_set_by(prefix, sources)}") from None


def config_meta(cfgs: Configs) -> dict[str, Any]:
    """Every knob's effective value, nested by section, as results write it and ``--config`` reads
    it back (tuples stay tuples here; results.json writes lists)."""
    objects = {"adaptor": cfgs.adaptor, "protocol": cfgs.protocol, "coach": cfgs.coach, "policy": cfgs.policy}
    out: dict[str, Any] = {}
    for knob in knobs().values():
        section, *path = knob.key.split(".")
        obj = objects[section]
        table = out.setdefault(section, {})
        for name in path[:-1]:
            obj = getattr(obj, name)
            table = table.setdefault(name, {})
        table[path[-1]] = getattr(obj, path[-1])
    return out
