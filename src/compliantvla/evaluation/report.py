"""Reports: the terminal table and the results files (``results.json``, ``results.csv``).

``results.json`` (one file per evaluation run)::

    {
      "meta":     {...},            # as given: policy, severity, force limit, verdict rate, versions...
      "episodes": [record, ...],    # episode records, see ``metrics`` for the keys and units
      "summary":  [row, ...],       # ``metrics.summarize(episodes)``
      "paired":   [row, ...]        # ``metrics.paired_differences(episodes)``
    }

Plain JSON only: numpy scalars and arrays become numbers and lists, tuples lists, NaN and +-inf
become null.

``results.csv``: one row per episode. Scalars as they are; list fields flattened with the axis
before the unit (``peak_force_n`` -> ``peak_force_x_n``, ``peak_force_y_n``, ``peak_force_z_n``);
``stiffness_by_phase`` as ``stiffness_<phase>_mean_{x,y,z}_n_per_m`` and
``stiffness_<phase>_samples`` (min/max per phase are in ``results.json``); ``advice_log`` (the
coach's delivered advice, one entry each) only in ``results.json``. None and non-finite values are
empty cells.
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from rich import box
from rich.console import Console
from rich.table import Table

from compliantvla.evaluation.metrics import paired_differences, summarize
from compliantvla.files import read_json, read_npz  # noqa: F401  (re-exported: plots, cli)
from compliantvla.formats import Outcome, Stage

RESULTS_JSON = "results.json"
RESULTS_CSV = "results.csv"
JSON_ONLY_FIELDS: frozenset[str] = frozenset({"advice_log"})  # per-episode lists: results.json only

# Unit suffixes in our names, longest first, so "stiffness_n_per_m" splits as "stiffness" + "_n_per_m".
_UNIT_SUFFIXES = ("_ns_per_m", "_n_per_m", "_nm_per_rad", "_m_per_s", "_rad", "_nm", "_ns", "_n", "_m", "_s")
_AXES = {3: ("x", "y", "z"), 6: ("x", "y", "z", "rx", "ry", "rz")}
_CI_WIDTH = 140  # console width when not writing to a terminal (CI logs), unless COLUMNS says otherwise


# ---------------------------------------------------------------------------------------------- table


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.0f}%"


def _success_cell(row: Mapping[str, Any]) -> str:
    lo, hi = row["success_ci95"]
    return f"{row['successes']}/{row['episodes']} {_pct(row['success_rate'])} [{100 * lo:.0f}-{100 * hi:.0f}]"


def _count_cell(row: Mapping[str, Any], outcome: str) -> str:
    return f"{row[f'{outcome}_count']} ({_pct(row[f'{outcome}_rate'])})"


def _pp(x: float | None) -> str:
    """A difference of fractions as signed percentage points, ASCII only (CI logs)."""
    return "n/a" if x is None else f"{100.0 * x:+.0f} pp"


def paired_line(diff: Mapping[str, Any]) -> str:
    """One line of text for one ``paired_differences`` row."""
    head = f"{diff['task']} / {diff['policy']}, adaptor - baseline"
    if not diff["n_pairs"]:
        return f"{head}: no seed run in both stages"
    return (
        f"{head} over {diff['n_pairs']} paired seeds: success {_pp(diff['success_rate_diff'])} "
        f"(only adaptor {diff['only_adaptor_succeeded']}, only baseline {diff['only_baseline_succeeded']}, "
        f"McNemar p={diff['mcnemar_p']:.2f}), force violations {_pp(diff['force_violation_rate_diff'])}"
    )


def _default_console() -> Console:
    console = Console()
    if not console.is_terminal and "COLUMNS" not in os.environ:
        # Rich falls back to 80 columns without a TTY, which wraps the table in CI logs.
        console = Console(width=_CI_WIDTH)
    return console


def print_table(
    summary_rows: list[dict[str, Any]],
    diffs: list[dict[str, Any]],
    console: Console | None = None,
) -> None:
    """Print the per-(task, policy, stage) table, then one paired-difference line per (task, policy).

    Columns: task, policy, stage, success ("7/10 70% [40-89]": count, rate, Wilson 95% interval in %),
    force-violation failures, timeouts, errors (count and rate each; plus task failures when any
    row has one), median peak |F| [N] (median
    over episodes of the largest per-axis peak). Baseline and adaptor rows of a task sit together;
    tasks are separated by a rule. Without a terminal (CI logs) the output is plain text: no colour
    codes, ASCII box, 140 columns unless ``COLUMNS`` is set.
    """
    console = console or _default_console()
    table = Table(
        title="compliantvla evaluation",
        box=box.ROUNDED if console.is_terminal else box.ASCII,
        header_style="bold",
        safe_box=True,
    )
    table.add_column("task", overflow="fold")
    table.add_column("policy", overflow="fold")
    table.add_column("stage", no_wrap=True)
    table.add_column("success", justify="right", no_wrap=True)
    table.add_column("force viol.", justify="right", no_wrap=True)
    table.add_column("timeouts", justify="right", no_wrap=True)
    table.add_column("errors", justify="right", no_wrap=True)
    # Only tasks with their own failure rule (e.g. the box tipped) have this outcome; no empty column.
    task_failures = any(row.get("task_failure_count") for row in summary_rows)
    if task_failures:
        table.add_column("task failures", justify="right", no_wrap=True)
    table.add_column("median peak |F| [N]", justify="right", no_wrap=True)

    previous_task = None
    for row in summary_rows:
        if previous_task is not None and row["task"] != previous_task:
            table.add_section()
        previous_task = row["task"]
        peak = row.get("median_peak_force_n")
        cells = [
            str(row["task"]),
            str(row["policy"]),
            str(row["stage"]),
            _success_cell(row),
            _count_cell(row, Outcome.FORCE_VIOLATION),
            _count_cell(row, Outcome.TIMEOUT),
            _count_cell(row, "error"),
        ]
        if task_failures:
            cells.append(_count_cell(row, Outcome.TASK_FAILURE))
        table.add_row(
            *cells,
            "-" if peak is None else f"{peak:.1f}",
            style="bold" if row["stage"] == Stage.ADAPTOR else None,
        )
    console.print(table)
    for diff in diffs:
        console.print(paired_line(diff), markup=False, highlight=False, soft_wrap=True)


# ---------------------------------------------------------------------------------------------- files


def to_jsonable(value: Any) -> Any:
    """``value`` as plain JSON data: numpy to Python, tuples to lists, NaN/inf to None, Paths to str.

    Enums become their values, dataclasses dicts; anything else raises TypeError.
    """
    if isinstance(value, enum.Enum):  # before str: str(Phase.CONTACT) is "Phase.CONTACT"
        return to_jsonable(value.value)
    if isinstance(value, Mapping):
        return {str(k.value if isinstance(k, enum.Enum) else k): to_jsonable(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if isinstance(value, np.ndarray):
        return [to_jsonable(v) for v in value.tolist()]
    if isinstance(value, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot write {type(value).__name__} to results.json: {value!r}")


def _flat_name(key: str, axis: str) -> str:
    for suffix in _UNIT_SUFFIXES:
        if key.endswith(suffix) and len(key) > len(suffix):
            return f"{key[: -len(suffix)]}_{axis}{suffix}"
    return f"{key}_{axis}"


def _flatten_list(key: str, values: list[Any], out: dict[str, Any]) -> None:
    labels = _AXES.get(len(values), tuple(str(i) for i in range(len(values))))
    for label, v in zip(labels, values, strict=True):
        out[_flat_name(key, label)] = v


def flatten_record(record: Mapping[str, Any]) -> dict[str, Any]:
    """One episode record as one flat CSV row (see the module docstring for the column names)."""
    rec = to_jsonable(record)
    out: dict[str, Any] = {}
    for key, value in rec.items():
        if key in JSON_ONLY_FIELDS:
            continue
        if key == "stiffness_by_phase" and isinstance(value, Mapping):
            for phase, stats in value.items():
                stem = f"stiffness_{str(phase).lower()}"
                if isinstance(stats.get("mean"), list):
                    _flatten_list(f"{stem}_mean_n_per_m", stats["mean"], out)
                out[f"{stem}_samples"] = stats.get("samples")
        elif isinstance(value, list):
            _flatten_list(key, value, out)
        elif isinstance(value, Mapping):
            for sub, v in flatten_record({f"{key}_{k}": v for k, v in value.items()}).items():
                out[sub] = v
        else:
            out[key] = value
    return out


def _atomic_write(path: Path, write: Any, newline: str | None = None) -> None:
    """Write via a temporary file in the same folder, then rename: no half-written results."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_results(
    out_dir: str | os.PathLike[str], records: list[dict[str, Any]], meta: dict[str, Any]
) -> dict:
    """Write ``out_dir/results.json`` and ``out_dir/results.csv``; return the JSON document written.

    The document is {"meta", "episodes", "summary", "paired"} (module docstring), converted to plain
    JSON (NaN/inf -> null), so it equals what ``load_results`` reads back. ``out_dir`` is created if
    needed; both files are replaced atomically.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = to_jsonable(
        {
            "meta": meta,
            "episodes": records,
            "summary": summarize(records),
            "paired": paired_differences(records),
        }
    )
    _atomic_write(out / RESULTS_JSON, lambda f: (json.dump(doc, f, indent=2, allow_nan=False), f.write("\n")))

    rows = [flatten_record(r) for r in doc["episodes"]]
    fields: dict[str, None] = {}
    for row in rows:
        fields.update(dict.fromkeys(row))

    def write_csv(f: Any) -> None:
        writer = csv.DictWriter(f, fieldnames=list(fields), restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})

    _atomic_write(out / RESULTS_CSV, write_csv, newline="")
    return doc


def load_results(path: str | os.PathLike[str]) -> dict:
    """Read a ``results.json`` (the file, or the folder holding it) as written by ``write_results``."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULTS_JSON
    doc = read_json(p, "results file")
    if not isinstance(doc, dict) or not {"meta", "episodes"} <= doc.keys():
        raise ValueError(f"{p} is not a compliantvla results file (needs 'meta' and 'episodes')")
    return doc
