"""Reports: the rich table (with and without a terminal) and results.json / results.csv."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from compliantvla.evaluation.metrics import paired_differences, summarize
from compliantvla.evaluation.report import (
    flatten_record,
    load_results,
    print_table,
    read_json,
    read_npz,
    to_jsonable,
    write_results,
)


def episode(stage: str, seed: int, outcome: str, task: str = "T4") -> dict:
    return {
        "task": task,
        "stage": stage,
        "seed": np.int64(seed),
        "outcome": outcome,
        "peak_force_n": np.array([12.5, 3.0, 41.0], dtype=np.float32),
        "violation_samples": np.int32(2),
        "steps": 120,
        "policy": "scripted",
        "coach": "rules" if stage == "adaptor" else "none",
        "time_to_success_s": np.float64(4.5) if outcome == "success" else None,
        "mean_contact_force_n": float("nan"),
        "force_violation_physics": np.bool_(outcome == "force_violation"),
        "stiffness_by_phase": {
            "Contact": {
                "mean": np.array([400.0, 400.0, 200.0]),
                "min": [300.0] * 3,
                "max": [500.0] * 3,
                "samples": 7,
            }
        }
        if stage == "adaptor"
        else {},
    }


@pytest.fixture
def records() -> list[dict]:
    base = ["success"] * 3 + ["force_violation"] * 6 + ["timeout"]
    adap = ["success"] * 7 + ["force_violation", "timeout", "error"]
    return [episode("baseline", s, o) for s, o in enumerate(base)] + [
        episode("adaptor", s, o) for s, o in enumerate(adap)
    ]


def render(records: list[dict], terminal: bool) -> str:
    buf = io.StringIO()
    console = Console(
        file=buf, width=130, force_terminal=terminal, color_system="standard" if terminal else None
    )
    print_table(summarize(records), paired_differences(records), console=console)
    return buf.getvalue()


def test_table_cells_and_paired_line(records: list[dict]) -> None:
    out = render(records, terminal=False)
    assert "7/10 70% [40-89]" in out  # Wilson 7/10 = (0.3968, 0.8922)
    assert "3/10 30% [11-60]" in out
    assert "6 (60%)" in out  # baseline force-violation failures
    assert "1 (10%)" in out  # adaptor errors
    assert "41.0" in out  # median peak |F|: max over axes
    lines = out.splitlines()
    assert lines.index(next(ln for ln in lines if "baseline" in ln)) < lines.index(
        next(ln for ln in lines if "adaptor " in ln)
    )
    paired = [ln for ln in lines if ln.startswith("T4 / scripted")]
    assert len(paired) == 1
    assert "success +40 pp" in paired[0] and "only adaptor 4" in paired[0] and "only baseline 0" in paired[0]
    assert "force violations -50 pp" in paired[0]


def test_table_without_tty_is_plain_ascii(records: list[dict]) -> None:
    out = render(records, terminal=False)
    assert "\x1b[" not in out  # no colour codes in CI logs
    assert out.isascii()
    table_lines = [ln for ln in out.splitlines() if ln[:1] in "|+"]
    assert len(table_lines) >= 6 and max(len(ln) for ln in table_lines) <= 130
    # Paired lines are never hard-wrapped (one greppable line per task in a log).
    assert sum(ln.startswith("T4 / scripted") and ln.rstrip().endswith("pp") for ln in out.splitlines()) == 1
    # A terminal gets styles; the content is the same.
    styled = render(records, terminal=True)
    assert "\x1b[" in styled and "7/10 70% [40-89]" in styled


def test_table_handles_no_paired_seeds_and_missing_peaks() -> None:
    recs = [{**episode("baseline", 0, "error"), "peak_force_n": None}]
    out = render(recs, terminal=False)
    assert "0/1 0% [0-79]" in out
    assert "no seed run in both stages" in out


def test_to_jsonable() -> None:
    data = {
        "a": np.float32(1.5),
        "b": np.array([1, 2], dtype=np.int16),
        "c": (np.nan, np.inf, -np.inf, 2.0),
        "d": np.bool_(True),
        "e": {1: Path("x/y")},
        "f": np.array([[np.nan, 1.0]]),
    }
    out = to_jsonable(data)
    assert out == {
        "a": 1.5,
        "b": [1, 2],
        "c": [None, None, None, 2.0],
        "d": True,
        "e": {"1": "x/y"},
        "f": [[None, 1.0]],
    }
    assert type(out["a"]) is float and type(out["b"][0]) is int and type(out["d"]) is bool
    json.dumps(out, allow_nan=False)
    with pytest.raises(TypeError):
        to_jsonable({"x": object()})


def test_write_and_load_results_roundtrip(tmp_path: Path, records: list[dict]) -> None:
    meta = {"policy": "scripted", "severity": np.float64(0.5), "force_limit_n": 30.0, "verdict_rate_hz": 20}
    out_dir = tmp_path / "run" / "nested"
    written = write_results(out_dir, records, meta)
    text = (out_dir / "results.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert '"mean_contact_force_n": null' in text
    loaded = load_results(out_dir / "results.json")
    assert loaded == written
    assert load_results(out_dir) == written  # the folder works too
    assert set(loaded) == {"meta", "episodes", "summary", "paired"}
    assert loaded["meta"]["severity"] == 0.5
    assert len(loaded["episodes"]) == 20 and loaded["episodes"][0]["seed"] == 0
    assert loaded["episodes"][0]["peak_force_n"] == pytest.approx([12.5, 3.0, 41.0])
    # The summary read back equals the summary of the records read back.
    assert loaded["summary"] == to_jsonable(summarize(loaded["episodes"]))
    assert loaded["paired"][0]["success_rate_diff"] == pytest.approx(0.4)
    assert not list(out_dir.glob(".*.tmp"))  # no temporary files left behind


def test_results_csv_one_row_per_episode(tmp_path: Path, records: list[dict]) -> None:
    write_results(tmp_path, records, {})
    with (tmp_path / "results.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(records)
    cols = rows[0].keys()
    for col in (
        "task",
        "stage",
        "seed",
        "outcome",
        "peak_force_x_n",
        "peak_force_y_n",
        "peak_force_z_n",
        "stiffness_contact_mean_z_n_per_m",
        "stiffness_contact_samples",
    ):
        assert col in cols
    assert "peak_force_n" not in cols and "stiffness_by_phase" not in cols
    assert float(rows[0]["peak_force_z_n"]) == pytest.approx(41.0)
    assert rows[0]["mean_contact_force_n"] == ""  # NaN -> empty cell
    assert rows[0]["stiffness_contact_mean_z_n_per_m"] == ""  # baseline: no phases
    adaptor = next(r for r in rows if r["stage"] == "adaptor")
    assert float(adaptor["stiffness_contact_mean_z_n_per_m"]) == 200.0


def test_flatten_names_axis_before_unit() -> None:
    flat = flatten_record({"stiffness_n_per_m": [1, 2, 3], "wrench_n": list(range(6)), "q": [0.1, 0.2]})
    assert list(flat) == [
        "stiffness_x_n_per_m",
        "stiffness_y_n_per_m",
        "stiffness_z_n_per_m",
        "wrench_x_n",
        "wrench_y_n",
        "wrench_z_n",
        "wrench_rx_n",
        "wrench_ry_n",
        "wrench_rz_n",
        "q_0",
        "q_1",
    ]


def test_load_results_rejects_other_json(tmp_path: Path) -> None:
    p = tmp_path / "other.json"
    p.write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError):
        load_results(p)


def test_bad_files_are_one_line_naming_the_file(tmp_path: Path) -> None:
    """Truncated, corrupted (a member's bytes flipped: the error comes on read, not on open)
    and not-a-zip .npz files, and JSON broken on line 2: ValueError with the path, never BadZipFile."""
    arrays = {"time_s": np.arange(300.0), "wrench_n": np.ones((300, 6))}
    np.savez_compressed(tmp_path / "z.npz", **arrays)
    np.savez(tmp_path / "u.npz", **arrays)
    good = {name: (tmp_path / name).read_bytes() for name in ("z.npz", "u.npz")}
    assert set(read_npz(tmp_path / "z.npz")) == set(arrays)
    (tmp_path / "cut.npz").write_bytes(good["z.npz"][: len(good["z.npz"]) // 2])
    for name, data in good.items():
        flipped = bytearray(data)
        flipped[200:260] = bytes(b ^ 0xFF for b in flipped[200:260])
        (tmp_path / f"flipped_{name}").write_bytes(bytes(flipped))
    (tmp_path / "text.npz").write_text("hello")
    (tmp_path / "empty.npz").write_bytes(b"")
    for name, phrase in [
        ("cut.npz", "not a readable .npz (BadZipFile"),
        ("flipped_z.npz", "not a readable .npz ("),  # CRC or zlib error, by where the flip lands
        ("flipped_u.npz", "not a readable .npz (BadZipFile: Bad CRC-32"),
        ("text.npz", "not an .npz (no zip header"),
        ("empty.npz", "not an .npz (no zip header"),
    ]:
        with pytest.raises(ValueError) as err:
            read_npz(tmp_path / name, "trace file")
        assert str(err.value).startswith(f"trace file {tmp_path / name}: {phrase}"), err.value
        assert "\n" not in str(err.value)
    (tmp_path / "results.json").write_text('{"meta": {},\n "episodes": [1,, 2]}')
    with pytest.raises(ValueError, match=r"results file .*results\.json: invalid JSON at line 2 column 17"):
        load_results(tmp_path)
    (tmp_path / "latin1.json").write_bytes(b'{"a": "\xe9"}')
    with pytest.raises(ValueError, match=r"latin1\.json: not UTF-8 text"):
        read_json(tmp_path / "latin1.json")


def test_default_console_without_tty_does_not_squeeze(
    records: list[dict], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("COLUMNS", raising=False)
    monkeypatch.delenv("FORCE_COLOR", raising=False)
    print_table(summarize(records), paired_differences(records))
    out = capsys.readouterr().out
    assert "\x1b[" not in out
    row = next(ln for ln in out.splitlines() if "7/10" in ln)
    assert "7/10 70% [40-89]" in row and "adaptor" in row  # one row, not wrapped at 80 columns


def test_task_failure_column_only_when_present(records: list[dict]) -> None:
    assert "task failures" not in render(records, terminal=False)
    tipped = [*records, episode("adaptor", 50, "task_failure")]
    out = render(tipped, terminal=False)
    assert "task failures" in out and "1 (9%)" in out  # 1 of the adaptor's 11 episodes


def test_enums_and_dataclasses_become_plain_values() -> None:
    import dataclasses

    from compliantvla.coach.base import Phase  # a (str, Enum): str(Phase.CONTACT) is "Phase.CONTACT"

    @dataclasses.dataclass
    class Stats:
        queries: int
        latency_s: np.float64

    out = to_jsonable({"phase": Phase.CONTACT, Phase.CONTACT: 1, "stats": Stats(3, np.float64(np.nan))})
    assert out == {"phase": "Contact", "Contact": 1, "stats": {"queries": 3, "latency_s": None}}
    assert type(out["phase"]) is str
