"""The report: report.md and a self-contained report.html from a real (short) severity sweep,
opened in headless Chromium (Debian's ``chromium``; scripts/setup.sh installs it)."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from compliantvla.cli import main
from compliantvla.evaluation.html_report import write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SECTIONS = (
    "Success per task",
    "Outcomes and force verdicts",
    "Paired differences",
    "Stiffness per phase",
    "Robustness to the stand-in's errors",
    "Force and stiffness profiles",
)


class _Images(HTMLParser):
    """The page's <img> sources and whether anything else is fetched (it must not be)."""

    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.external: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "img":
            self.sources.append(a.get("src") or "")
        for key in ("src", "href"):
            if tag != "img" and a.get(key):
                self.external.append(f"{tag} {a[key]}")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-severity eval of R2 (2 seeds, 30 env steps): every section of the report has data."""
    out = tmp_path_factory.mktemp("sweep")
    argv = ["eval", "--tasks", "R2", "--episodes", "2", "--max-steps", "30", "--severity", "0,1"]
    assert main([*argv, "--workers", "1", "--out", str(out)]) == 0  # eval writes the report itself
    return out


def test_eval_writes_markdown_and_html_with_every_section(run_dir: Path) -> None:
    md = (run_dir / "report.md").read_text()
    page = (run_dir / "report.html").read_text()
    for title in SECTIONS:
        assert f"## {title}" in md and f"<h2>{title}" in page.replace("&#x27;", "'")
    assert "force_violation_env" in md and "1 kHz verdict trips" in md and "McNemar p" in md
    # the markdown links figures that exist; the HTML holds the same figures inline
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert links and all((run_dir / link).is_file() for link in links)
    parser = _Images()
    parser.feed(page)
    assert not parser.external, parser.external  # self-contained: nothing fetched
    assert len(parser.sources) == len(links)
    for src in parser.sources:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        img = Image.open(io.BytesIO(base64.b64decode(data)))
        img.load()
        assert img.width > 300 and img.height > 200


def test_report_command_rewrites_the_report(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (run_dir / "report.html").unlink()
    assert main(["report", str(run_dir)]) == 0
    assert (run_dir / "report.html").is_file()
    assert str(run_dir / "report.html") in capsys.readouterr().out


def test_report_of_a_folder_without_results_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "neither results.json nor episodes.jsonl" in err[0]


def _chromium(*args: str, tmp: Path) -> str:
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        f"--user-data-dir={tmp / 'profile'}",
        *args,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def _title(dom: str) -> str:
    found = re.search(r"<title>([^<]*)</title>", dom)
    assert found, dom[:500]
    return found.group(1)


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (scripts/setup.sh installs it)")
def test_report_opens_in_headless_chromium_with_every_image(run_dir: Path, tmp_path: Path) -> None:
    page = run_dir / "report.html"
    n_figures = (run_dir / "report.md").read_text().count("![")
    # the page's own script sets the title once every image has decoded
    assert _title(_chromium("--dump-dom", page.as_uri(), tmp=tmp_path)) == (
        f"report ready: {n_figures}/{n_figures} images"
    )
    shot = tmp_path / "report.png"
    _chromium(
        f"--screenshot={shot}", "--window-size=1280,2400", "--hide-scrollbars", page.as_uri(), tmp=tmp_path
    )
    pixels = np.asarray(Image.open(shot).convert("RGB"), dtype=np.int16)
    assert pixels.shape[:2] == (2400, 1280)
    non_white = (pixels < 235).any(axis=2).mean()
    colours = len(np.unique(pixels.reshape(-1, 3), axis=0))
    assert non_white > 0.05 and colours > 50, (non_white, colours)  # text, tables and figures drawn

    # the check can fail: one image's data broken -> the page says so
    broken = tmp_path / "broken.html"
    text = page.read_text()
    start = text.index("data:image/png;base64,") + len("data:image/png;base64,")
    broken.write_text(text[:start] + "AAAA" + text[start + 400 :])
    assert _title(_chromium("--dump-dom", broken.as_uri(), tmp=tmp_path)).startswith("report broken:")


def test_report_of_older_results_without_traces_or_new_keys(tmp_path: Path) -> None:
    """A results.json written before the journal (no episodes.jsonl, no traces, no
    force_violation_env): the report still renders, with '-' where a verdict was not recorded."""
    from compliantvla.evaluation.report import write_results

    def rec(stage: str, seed: int, outcome: str) -> dict:
        return {
            "task": "R1", "stage": stage, "seed": seed, "outcome": outcome, "policy": "scripted",
            "coach": "offline" if stage == "adaptor" else "none", "steps": 50,
            "peak_force_n": [10.0, 5.0, 40.0], "force_violation_physics": outcome != "success",
            "stiffness_by_phase": {"Contact": {"mean": [500.0] * 3, "min": [400.0] * 3, "max": [600.0] * 3,
                                               "samples": 9}} if stage == "adaptor" else {},
        }  # fmt: skip

    records = [rec("baseline", s, "force_violation") for s in range(3)]
    records += [rec("adaptor", s, "success") for s in range(3)]
    write_results(tmp_path, records, {"policy": "scripted", "force_limit_n": 30.0})
    files = write_report(tmp_path)
    md = files.markdown.read_text()
    assert "| R1 | scripted | baseline | 3 | 0 | 3 | 0 | 0 | 0 | - | 3 |" in md
    assert "| R1 | scripted | 3 | 0/3 [0-56%] | 3/3 [44-100%] | +100 pp | 3 / 0 | 0.250 |" in md
    assert [p.name for p in files.figures] == [
        "success_by_task.png",
        "outcomes.png",
        "stiffness_by_phase.png",
    ]
    assert "Robustness" not in md and "profiles" not in md
