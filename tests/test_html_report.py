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


# ---------------------------------------------------------------------------------------------- the paper

PAPER_TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "compliantvla-adaptor.tex"
# What the paper's .tex states in numbers (read by hand from its Results sections; the test below
# checks these against the .tex itself where it is on disk)
PAPER_AVERAGE = {"baseline": 0.0986, "adaptor": 0.1729}  # "increases from 9.86% to 17.29%"
PAPER_MAX = {"baseline": 0.54, "adaptor": 0.76}  # "a maximum success rate of only 54%" / "76%"
PAPER_STIFFNESS = {"R1": [800.0, 1000.0], "R2": [400.0, 600.0]}  # push / wipe, real world


def test_paper_results_file_holds_what_the_paper_says() -> None:
    from compliantvla.evaluation.html_report import load_paper_results

    paper = load_paper_results()
    assert "tab:task_list_simulation" in paper["source"] and "Simulation results" in paper["source"]
    sim, real = paper["simulation"], paper["real_world"]
    assert sim["average_success_rate"] == PAPER_AVERAGE and sim["max_success_rate"] == PAPER_MAX
    assert {t: real["tasks"][t]["adaptor_stiffness_range"] for t in ("R1", "R2")} == PAPER_STIFFNESS
    assert paper["force_rule"]["limit_n"] == 30.0 and paper["force_rule"]["consecutive_violations"] == 3
    assert list(sim["tasks"]) == [f"T{i}" for i in range(1, 9)]
    # the .tex has no per-task success rate (only a bar chart image): none is made up
    assert all(t["success_rate"] is None for t in [*sim["tasks"].values(), *real["tasks"].values()])
    assert sim["tasks"]["T1"]["vlas"] == ["RDT-1B"] and sim["tasks"]["T6"]["vlas"] == ["Pi0", "OpenVLA-oft"]
    assert "T2b" in paper["unmapped"]


@pytest.mark.skipif(not PAPER_TEX.is_file(), reason=f"the paper's source is not here ({PAPER_TEX})")
def test_paper_results_file_matches_the_tex() -> None:
    from compliantvla.evaluation.html_report import load_paper_results

    tex = PAPER_TEX.read_text(encoding="utf-8")
    paper = load_paper_results()
    sim, real = paper["simulation"], paper["real_world"]
    avg = re.search(r"increases from ([\d.]+)\\% to ([\d.]+)\\%", tex)
    assert avg and [float(v) / 100 for v in avg.groups()] == pytest.approx(list(PAPER_AVERAGE.values()))
    assert [float(v) / 100 for v in re.findall(r"maximum success rate of only (\d+)\\%", tex)] == list(
        PAPER_MAX.values()
    )
    # every percentage in the text: the damping ratio, "0% in some tasks", the maxima and averages,
    # so there is no per-task success rate the JSON could have missed
    assert set(re.findall(r"([\d.]+(?:--[\d.]+)?)\\%", tex)) == {"10--20", "0", "54", "76", "9.86", "17.29"}
    wipe = re.search(r"stiffness in range of \$\[(\d+),(\d+)\]\$", tex)
    push = re.search(r"higher stiffness in \$\[(\d+),(\d+)\]\$", tex)
    assert wipe and push
    assert real["tasks"]["R2"]["adaptor_stiffness_range"] == [float(v) for v in wipe.groups()]
    assert real["tasks"]["R1"]["adaptor_stiffness_range"] == [float(v) for v in push.groups()]
    assert "(7/8)" in tex and sim["tasks_improved"] == "7/8"
    assert "force threshold of 30N" in tex and "three consecutive" in tex
    # the task table: Task N & (\textbf{Name}) description
    rows = re.findall(r"Task (\d) & \(\\textbf\{([^}]+)\}\) ([^\\]+)", tex)
    assert [(f"T{n}", name) for n, name, _ in rows] == [(t, v["name"]) for t, v in sim["tasks"].items()]
    for n, _, start in rows:
        assert sim["tasks"][f"T{n}"]["description"].startswith(start.strip())
    for task in ("R1", "R2"):
        assert real["tasks"][task]["name"] in tex


def test_paper_section_beside_a_real_run(run_dir: Path) -> None:
    md = (run_dir / "report.md").read_text()
    sec = md.split("## The paper's numbers (reference)", 1)[1].split("\n## ", 1)[0]
    assert "A reference, not a replication" in sec
    assert "scripted stand-in" in sec and "RDT-1B on ManiSkill; Pi0, OpenVLA-oft on LIBERO" in sec
    lo, hi = PAPER_STIFFNESS["R2"]
    rows = [ln for ln in sec.splitlines() if ln.startswith("| R2 |")]
    assert len(rows) == 2  # one per severity (two stand-in policies)
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[2] == "real world: wipe the whiteboard and clean the mark" and cells[3] == "Pi0.5"
        assert cells[4] == "not reported" and cells[7] == f"{lo:.0f}-{hi:.0f}"
        assert cells[8].endswith(" N/m")  # our applied stiffness beside it
    avg = f"{100 * PAPER_AVERAGE['baseline']:.2f}% -> {100 * PAPER_AVERAGE['adaptor']:.2f}%"
    assert avg == "9.86% -> 17.29%" and avg in sec
    assert "- (no simulation task of the paper in this run)" in sec


def test_paper_section_for_simulation_tasks(tmp_path: Path) -> None:
    """A LIBERO task the paper reports (T4) and one it cannot be mapped for (T2b)."""
    from compliantvla.evaluation.report import write_results

    def rec(task: str, stage: str, seed: int, outcome: str) -> dict:
        return {"task": task, "stage": stage, "seed": seed, "outcome": outcome, "policy": "scripted",
                "coach": "rules" if stage == "adaptor" else "none", "steps": 50}  # fmt: skip

    records = [rec("T4", "baseline", s, "force_violation" if s else "success") for s in range(4)]
    records += [rec("T4", "adaptor", s, "success") for s in range(4)]
    records += [rec("T2b", stage, 0, "success") for stage in ("baseline", "adaptor")]
    write_results(tmp_path, records, {"policy": "scripted stand-in (test)", "coach": "rules"})
    md = write_report(tmp_path).markdown.read_text()
    sec = md.split("## The paper's numbers (reference)", 1)[1].split("\n## ", 1)[0]
    row = next(ln for ln in sec.splitlines() if ln.startswith("| T4 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:8] == [
        "T4",
        "scripted",
        "Task 4: Open Drawer (LIBERO, simulation)",
        "Pi0, OpenVLA-oft",
        "not in the text (bar chart only)",
        "25% -> 100%",
        "75% -> 0%",
        "-",
    ]
    assert "frequently end in force violations" in cells[9]
    assert "| T2b |" not in sec and "Left out (not mapped unambiguously to the paper): T2b:" in sec
    assert "| average success over the simulation tasks, baseline -> adaptor | 9.86% -> 17.29%" in sec
    assert "scripted: 25.00% -> 100.00% (mean over 1 task)" in sec
    assert (
        "| highest success of any task (and VLA), baseline / adaptor | 54% / 76% | scripted: 25% / 100% |"
        in sec
    )
    assert "scripted: 1/1" in sec and "scripted stand-in (test)" in sec


# ---------------------------------------------------------------------------------------------- --episodes


def _profile_captions(md: str) -> list[str]:
    sec = md.split("## Force and stiffness profiles", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"!\[([^\]]*)\]\(report/([^)]+)\)", sec)


def test_report_draws_the_chosen_episodes_only(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    default = _profile_captions((run_dir / "report.md").read_text())
    assert [f for _, f in default] == ["R2_severity_0_profile.png", "R2_severity_1_profile.png"]
    try:
        assert main(["report", str(run_dir), "--episodes", "R2:adaptor:1:1, R2:baseline:0"]) == 0
        md = (run_dir / "report.md").read_text()
        chosen = _profile_captions(md)
        # the baseline without a severity: the episode at both severities of the sweep
        assert [f for _, f in chosen] == [
            "R2_adaptor_1_severity_1_profile.png",
            "R2_baseline_0_severity_0_profile.png",
            "R2_baseline_0_severity_1_profile.png",
        ]
        assert chosen[0][0].startswith("R2 adaptor, seed 1, severity 1, ")
        assert "Episodes chosen with `--episodes`: R2:adaptor:1:1, R2:baseline:0." in md
        page = (run_dir / "report.html").read_text()
        n_img = md.count("![")
        assert page.count("<img ") == n_img and f'data-figures="{n_img}"' in page
        for _, name in chosen:
            img = Image.open(run_dir / "report" / name)
            assert img.width > 300 and img.height > 200
    finally:
        assert main(["report", str(run_dir)]) == 0  # the default again, for the tests after this one
    assert [f for _, f in _profile_captions((run_dir / "report.md").read_text())] == [f for _, f in default]
    capsys.readouterr()


@pytest.mark.parametrize(
    ("choice", "phrase"),
    [
        ("R2:adaptor:7", "--episodes R2:adaptor:7: not in the run"),
        ("R1:adaptor:0", "--episodes R1:adaptor:0: not in the run"),
        ("R2:adaptor:0:0.5", "--episodes R2:adaptor:0:0.5: not in the run"),
        ("R2:adapter:0", "stage must be one of baseline, adaptor"),
        ("R2:adaptor:first", "seed must be an integer"),
        ("R2:adaptor", "expected TASK:STAGE:SEED or TASK:STAGE:SEED:SEVERITY"),
    ],
)
def test_bad_episodes_is_one_line_and_writes_nothing(
    run_dir: Path, capsys: pytest.CaptureFixture[str], choice: str, phrase: str
) -> None:
    before = (run_dir / "report.md").read_text()
    assert main(["report", str(run_dir), "--episodes", choice]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and phrase in err[0] and "Traceback" not in captured.err, captured.err
    assert not captured.out
    assert (run_dir / "report.md").read_text() == before
    if "not in the run" in phrase:
        assert "(it holds tasks R2; stages baseline, adaptor; seeds 0-1; severities 0, 1)" in err[0]
