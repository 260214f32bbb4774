"""Plots: files exist, are PNGs of a sensible size, and show what they claim (limit line, phases)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from compliantvla.coach.base import PHASES
from compliantvla.evaluation.metrics import summarize
from compliantvla.evaluation.plots import (
    PHASE_COLORS,
    STAGE_COLORS,
    phase_spans,
    plot_outcomes,
    plot_robustness,
    plot_task_comparison,
    plot_trace,
)

DPI = 50  # small images keep the tests fast
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_trace(n: int = 120, coached: bool = True) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.05
    q = n // 4
    phase = np.array(["Free_motion"] * q + ["Approaching"] * q + ["Contact"] * q + ["Retreat"] * (n - 3 * q))
    contact = phase == "Contact"
    wrench = np.zeros((n, 6))
    wrench[:, 2] = np.where(contact, -25.0, -1.0)
    stiffness = np.where(contact[:, None], [400.0, 400.0, 200.0], [900.0, 900.0, 700.0])
    if not coached:
        phase = np.array([""] * n)
        stiffness = np.full((n, 3), 150.0)
    return {
        "time_s": t,
        "wrench_n": wrench,
        "stiffness_n_per_m": stiffness,
        "damping_ns_per_m": 0.15 * stiffness,
        "alpha": np.ones((n, 3)),
        "phase": phase,
        "ee_pos_m": np.zeros((n, 3)),
        "target_pos_m": np.zeros((n, 3)),
    }


def load_png(path: Path) -> np.ndarray:
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert path.stat().st_size > 5_000
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB"))


def has_colour(img: np.ndarray, hex_colour: str, min_pixels: int = 200) -> bool:
    rgb = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
    # Shading is drawn at alpha 0.8 over white: expect the blend, allow small antialiasing error.
    blended = 0.8 * rgb + 0.2 * 255
    close = np.all(np.abs(img.astype(float) - blended) <= 6, axis=-1)
    return int(close.sum()) >= min_pixels


def test_phase_colours_cover_the_coach_phases() -> None:
    assert set(PHASE_COLORS) == {p.value for p in PHASES}
    assert len(set(PHASE_COLORS.values())) == len(PHASE_COLORS)


def test_phase_spans() -> None:
    t = np.arange(6) * 0.5
    spans = phase_spans(t, ["", "Contact", "Contact", "none", "Retreat", "Retreat"])
    assert spans == [("Contact", 0.5, 1.5), ("Retreat", 2.0, 3.0)]
    assert phase_spans(t, [""] * 6) == []


def test_plot_trace_png_with_phase_shading(tmp_path: Path) -> None:
    out = plot_trace(make_trace(), tmp_path / "sub" / "trace.png", "R1 adaptor seed 0", dpi=DPI)
    img = load_png(out)
    h, w, _ = img.shape
    assert 300 <= w <= 1000 and 200 <= h <= 800 and w > h
    for name, colour in PHASE_COLORS.items():
        assert has_colour(img, colour), f"no {name} shading"


def test_plot_trace_baseline_has_no_shading(tmp_path: Path) -> None:
    img = load_png(plot_trace(make_trace(coached=False), tmp_path / "b.png", "baseline", dpi=DPI))
    assert not any(has_colour(img, c) for c in PHASE_COLORS.values())


def test_plot_trace_rejects_bad_traces(tmp_path: Path) -> None:
    tr = make_trace()
    with pytest.raises(ValueError, match="samples"):
        plot_trace({**tr, "stiffness_n_per_m": tr["stiffness_n_per_m"][:-1]}, tmp_path / "x.png", "x")
    with pytest.raises(ValueError, match="lacks"):
        plot_trace({k: v for k, v in tr.items() if k != "wrench_n"}, tmp_path / "x.png", "x")
    assert not (tmp_path / "x.png").exists()


def test_plot_task_comparison(tmp_path: Path) -> None:
    # The baseline trace carries phases too (e.g. from the force monitor): still unshaded.
    baseline = {**make_trace(), "stiffness_n_per_m": np.full((120, 3), 150.0)}
    traces = {"baseline": baseline, "adaptor": make_trace()}
    img = load_png(plot_task_comparison("R1", traces, tmp_path / "cmp.png", dpi=DPI))
    h, w, _ = img.shape
    assert w > 1.5 * h  # two columns
    assert has_colour(img, PHASE_COLORS["Contact"])
    # Shading on the adaptor column (right half) only.
    assert not has_colour(img[:, : w // 2], PHASE_COLORS["Contact"], min_pixels=20)
    assert has_colour(img[:, w // 2 :], PHASE_COLORS["Contact"])
    # One stage missing still plots; unknown stage names do not.
    load_png(plot_task_comparison("R1", {"adaptor": make_trace()}, tmp_path / "one.png", dpi=DPI))
    with pytest.raises(ValueError):
        plot_task_comparison("R1", {"vic": make_trace()}, tmp_path / "bad.png", dpi=DPI)


def test_plot_outcomes(tmp_path: Path) -> None:
    records = []
    for task in ("T4", "R1"):
        for stage, ok in (("baseline", 3), ("adaptor", 7)):
            for seed in range(10):
                outcome = "success" if seed < ok else "force_violation"
                records.append(
                    {
                        "task": task,
                        "policy": "scripted",
                        "stage": stage,
                        "seed": seed,
                        "outcome": outcome,
                        "peak_force_n": [1.0, 1.0, 1.0],
                        "violation_samples": 0,
                        "steps": 10,
                        "coach": "rules",
                    }
                )
    img = load_png(plot_outcomes(summarize(records), tmp_path / "outcomes.png", dpi=DPI))
    assert img.shape[0] > 200 and img.shape[1] > 200
    with pytest.raises(ValueError):
        plot_outcomes([], tmp_path / "empty.png")


def test_plot_robustness(tmp_path: Path) -> None:
    records = []
    severities = {}
    for sev in (0.0, 0.5, 1.0):
        policy = f"scripted-R2(severity={sev:g})"
        severities[policy] = sev
        for stage in ("baseline", "adaptor"):
            for seed in range(4):
                fails = stage == "baseline" and seed < 4 * sev
                records.append(
                    {
                        "task": "R2",
                        "policy": policy,
                        "stage": stage,
                        "seed": seed,
                        "outcome": "force_violation" if fails else "success",
                        "peak_force_n": [1.0, 1.0, 40.0 if fails else 5.0],
                        "violation_samples": 3 if fails else 0,
                        "steps": 10,
                        "coach": "rules",
                    }
                )
    img = load_png(plot_robustness(summarize(records), severities, tmp_path / "robustness.png", dpi=DPI))
    for stage in ("baseline", "adaptor"):  # both curves are drawn in their stage colour
        rgb = np.array([int(STAGE_COLORS[stage][i : i + 2], 16) for i in (1, 3, 5)])
        assert int(np.all(np.abs(img.astype(float) - rgb) <= 12, axis=-1).sum()) >= 20
    with pytest.raises(ValueError):
        plot_robustness(summarize(records), {}, tmp_path / "none.png")
