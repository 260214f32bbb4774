"""Errors a user can act on: one line on stderr, no traceback, the right exit code.

Every case runs the real CLI as a subprocess (``python -m compliantvla.cli``). Exit codes: 2 for a
bad argument, value or path; 1 for a runtime failure (a server that is not up, every episode in
error, a coach that never answered). "Server down" uses a port that was bound and released, so
nothing listens there and the connection is refused at once.

Also here: the README's ``coach`` examples (vLLM, Ollama, OpenAI) run as written against the fake
OpenAI server (``tests/fake_openai_server.py``) with the frames a ``run`` saved, and ``run``
prints both force verdicts next to the outcome.
"""

from __future__ import annotations

import json
import re
import shlex
import socket
import subprocess
from pathlib import Path

import pytest

from cli_run import run_cli
from fake_openai_server import Reply, script_to_json, server_process

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--episodes", "1", "--max-steps", "5", "--workers", "1", "--no-plots"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_cli = run_cli


def _truncate(path: Path) -> None:
    """Keep the first half of a real file: what a copy cut short or a full disk leaves."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with a file in it (for --out on a file), a 64x64 PNG, and bad input files: real
    .npz files cut in half (a replay, a frames.npz, a run's trace.npz), JSON broken on line 2 (a
    replay, a results.json), a text file named .npz, and an episode recorded with no advice."""
    import numpy as np
    from PIL import Image

    from compliantvla.policies.replay import save_replay

    d = tmp_path_factory.mktemp("cli_errors")
    (d / "a_file.txt").write_text("not a folder\n")
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(d / "cam.png")
    _truncate(save_replay(d / "cut.npz", [np.zeros((10, 7))] * 20))
    (d / "text.npz").write_text("not a zip archive\n")
    (d / "broken.json").write_text('{"chunks": [\n  [[0, 0, 0, 0, 0, 0, 1]],,\n]}\n')
    frames = np.zeros((4, 32, 32, 3), np.uint8)
    np.savez(d / "frames_cut.npz", time_s=np.arange(4.0), wrist=frames, overview=frames)
    _truncate(d / "frames_cut.npz")
    (d / "cut_run").mkdir()
    np.savez_compressed(d / "cut_run" / "trace.npz", time_s=np.arange(500.0), wrench_n=np.zeros((500, 6)))
    _truncate(d / "cut_run" / "trace.npz")
    (d / "broken_eval").mkdir()
    (d / "broken_eval" / "results.json").write_text('{"meta": {},\n  "episodes": [}\n')
    no_advice = {"task": "R1", "stage": "adaptor", "seed": 0, "advice_log": []}
    (d / "no_advice.json").write_text(json.dumps({"meta": {}, "episode": no_advice}))
    (d / "no_advice_eval.json").write_text(json.dumps({"meta": {}, "episodes": [no_advice]}))
    return d


# (id, argv with {tmp} for the work folder and {port} for a port nobody listens on, exit code,
#  a phrase of the one-line error, extra environment)
CASES = [
    ("bad task id", ["eval", "--tasks", "R9", *FAST, "--out", "{tmp}/o"], 2, "unknown task(s) R9", {}),
    ("bad run task id", ["run", "--task", "T99", "--out", "{tmp}/o"], 2, "unknown task(s) T99", {}),
    ("bad severity", ["eval", "--severity", "abc", *FAST, "--out", "{tmp}/o"], 2, "argument --severity", {}),
    ("negative severity", ["eval", "--severity", "-1", *FAST, "--out", "{tmp}/o"], 2, "numbers >= 0", {}),
    ("run two severities", ["run", "--task", "R1", "--severity", "0,1"], 2, "one --severity value", {}),
    ("bad stages", ["eval", "--stages", "foo", *FAST, "--out", "{tmp}/o"], 2, "--stages entry", {}),
    ("empty stages", ["eval", "--stages", ",", *FAST, "--out", "{tmp}/o"], 2, "--stages names no stage", {}),
    ("episodes 0", ["eval", "--episodes", "0", "--out", "{tmp}/o"], 2, "argument --episodes", {}),
    ("episodes negative", ["eval", "--episodes", "-3", "--out", "{tmp}/o"], 2, "argument --episodes", {}),
    ("episodes not a number", ["eval", "--episodes", "x", "--out", "{tmp}/o"], 2, "whole number >= 1", {}),
    ("max steps 0", ["run", "--task", "R1", "--max-steps", "0"], 2, "argument --max-steps", {}),
    (
        "force limit 0",
        ["run", "--task", "R1", "--force-limit", "0", "--out", "{tmp}/o"],
        2,
        "--force-limit",
        {},
    ),
    (
        "bad choice",
        ["eval", "--coach", "gpt9", "--out", "{tmp}/o"],
        2,
        "argument --coach: invalid choice",
        {},
    ),
    ("unknown flag", ["eval", "--epsiodes", "3"], 2, "unrecognized arguments", {}),
    (
        "out is a file (eval)",
        ["eval", "--tasks", "R1", *FAST, "--out", "{tmp}/a_file.txt"],
        2,
        "is a file",
        {},
    ),
    ("out under a file (run)", ["run", "--task", "R1", "--out", "{tmp}/a_file.txt/x"], 2, "is a file", {}),
    ("plot missing folder", ["plot", "{tmp}/no_such_folder"], 2, "no such folder", {}),
    ("plot a file", ["plot", "{tmp}/a_file.txt"], 2, "is a file, not a folder", {}),
    ("plot empty folder", ["plot", "{tmp}"], 2, "holds neither results.json", {}),
    (
        "serve missing replay",
        ["serve", "--policy", "replay:{tmp}/missing.json", "--port", "{port}"],
        2,
        "does not exist",
        {},
    ),
    ("serve bad spec", ["serve", "--policy", "nospec", "--port", "{port}"], 2, "MODULE:FACTORY", {}),
    (
        "serve missing module",
        ["serve", "--policy", "no_such_module_xyz:make", "--port", "{port}"],
        2,
        "cannot import module 'no_such_module_xyz'",
        {},
    ),
    (
        "serve missing factory",
        ["serve", "--policy", "compliantvla.policies:nope", "--port", "{port}"],
        2,
        "has no attribute 'nope'",
        {},
    ),
    (
        "serve RDT without its variables",
        ["serve", "--policy", "compliantvla.policies.rdt:from_env"],
        2,
        "RDT_ROOT",
        {"RDT_ROOT": "", "RDT_PRETRAINED": ""},
    ),
    (
        "serve api key variable unset",
        ["serve", "--policy", "replay:x.json", "--api-key-env", "CVLA_NO_KEY_X"],
        2,
        "CVLA_NO_KEY_X",
        {},
    ),
    (
        "policy replay missing",
        ["run", "--task", "R1", "--policy", "replay", "--policy-replay", "{tmp}/m.json"],
        2,
        "does not exist",
        {},
    ),
    (
        "policy replay: spelling, missing",
        ["eval", "--tasks", "R1", *FAST, "--policy", "replay:{tmp}/m.json", "--out", "{tmp}/o"],
        2,
        "does not exist",
        {},
    ),
    (
        "policy module not on the path",
        ["run", "--task", "R1", "--policy", "no_such_module_xyz:make", "--out", "{tmp}/o"],
        2,
        "no module named 'no_such_module_xyz'",
        {},
    ),
    (
        "policy unknown kind",
        ["eval", "--tasks", "R1", *FAST, "--policy", "pi0", "--out", "{tmp}/o"],
        2,
        "MODULE:FACTORY",
        {},
    ),
    (
        "policy api key variable unset",
        ["eval", *FAST, "--policy", "openpi", "--policy-api-key-env", "CVLA_NO_KEY_X", "--out", "{tmp}/o"],
        2,
        "CVLA_NO_KEY_X",
        {},
    ),
    (
        "coach replay missing",
        ["eval", *FAST, "--coach", "replay", "--coach-replay", "{tmp}/m.json", "--out", "{tmp}/o"],
        2,
        "m.json",
        {},
    ),
    # bad files: each names the file and the problem, exit 2 (not BadZipFile's traceback)
    (
        "run: replay npz cut in half",
        ["run", "--task", "R1", "--policy", "replay:{tmp}/cut.npz", "--out", "{tmp}/o"],
        2,
        "replay file {tmp}/cut.npz: not a readable .npz (BadZipFile",
        {},
    ),
    (
        "eval: replay npz cut in half",
        ["eval", "--tasks", "R1", *FAST, "--policy", "replay:{tmp}/cut.npz", "--out", "{tmp}/o"],
        2,
        "replay file {tmp}/cut.npz: not a readable .npz",
        {},
    ),
    (
        "serve: replay npz cut in half",
        ["serve", "--policy", "replay:{tmp}/cut.npz", "--port", "{port}"],
        2,
        "replay file {tmp}/cut.npz: not a readable .npz",
        {},
    ),
    (
        "serve: replay npz that is text",
        ["serve", "--policy", "replay:{tmp}/text.npz", "--port", "{port}"],
        2,
        "replay file {tmp}/text.npz: not an .npz (no zip header",
        {},
    ),
    (
        "serve: replay JSON broken",
        ["serve", "--policy", "replay:{tmp}/broken.json", "--port", "{port}"],
        2,
        "replay file {tmp}/broken.json: invalid JSON at line 2 column 27",
        {},
    ),
    (
        "coach: frames.npz cut in half",
        ["coach", "--instruction", "wipe", "--force", "0,0,-8", "--frames", "{tmp}/frames_cut.npz"],
        2,
        "--frames {tmp}/frames_cut.npz: not a readable .npz",
        {},
    ),
    (
        "plot: trace.npz cut in half",
        ["plot", "{tmp}/cut_run"],
        2,
        "trace file {tmp}/cut_run/trace.npz: not a",
        {},
    ),
    (
        "plot: results.json broken",
        ["plot", "{tmp}/broken_eval"],
        2,
        "results file {tmp}/broken_eval/results.json: invalid JSON at line 2 column 16",
        {},
    ),
    (
        "coach replay: JSON broken",
        ["eval", *FAST, "--coach", "replay", "--coach-replay", "{tmp}/broken.json", "--out", "{tmp}/o"],
        2,
        "advice recording {tmp}/broken.json: invalid JSON at line 2 column 27",
        {},
    ),
    (
        "coach replay: nothing recorded (run)",
        [
            "run",
            "--task",
            "R1",
            "--coach",
            "replay",
            "--coach-replay",
            "{tmp}/no_advice.json",
            "--out",
            "{tmp}/o",
        ],
        2,
        "{tmp}/no_advice.json: the recorded episode R1 adaptor seed 0 has an empty advice_log",
        {},
    ),
    (
        "coach replay: nothing recorded (eval)",
        ["eval", "--tasks", "R1", *FAST, "--coach", "replay", "--coach-replay", "{tmp}/no_advice_eval.json"],
        2,
        "nothing to replay",
        {},
    ),
    (
        "coach openai without a key",
        ["eval", *FAST, "--coach", "openai", "--out", "{tmp}/o"],
        2,
        "OPENAI_API_KEY holds no API key",
        {"OPENAI_API_KEY": ""},
    ),
    (
        "coach: README example without images",
        [
            "coach",
            "--backend",
            "openai",
            "--base-url",
            "http://127.0.0.1:{port}/v1",
            "--instruction",
            "wipe",
            "--force",
            "0,0,-8",
        ],
        2,
        "needs both camera images",
        {},
    ),
    (
        "coach: server down",
        [
            "coach",
            "--backend",
            "openai",
            "--base-url",
            "http://127.0.0.1:{port}/v1",
            "--instruction",
            "wipe",
            "--force",
            "0,0,-8",
            "--wrist",
            "{tmp}/cam.png",
            "--overview",
            "{tmp}/cam.png",
        ],
        1,
        "Connection error",
        {},
    ),
    (
        "coach: no key for api.openai.com",
        [
            "coach",
            "--backend",
            "openai",
            "--instruction",
            "wipe",
            "--force",
            "0,0,-8",
            "--wrist",
            "{tmp}/cam.png",
            "--overview",
            "{tmp}/cam.png",
        ],
        2,
        "OPENAI_API_KEY",
        {"OPENAI_API_KEY": ""},
    ),
    (
        "coach: bad force",
        ["coach", "--instruction", "wipe", "--force", "1,2"],
        2,
        "--force expects 3 or 6",
        {},
    ),
    (
        "coach: missing frames",
        ["coach", "--instruction", "wipe", "--force", "0,0,-8", "--frames", "{tmp}/f.npz"],
        2,
        "--frames",
        {},
    ),
    (
        "coach: image not an image",
        ["coach", "--instruction", "wipe", "--force", "0,0,-8", "--wrist", "{tmp}/a_file.txt"],
        2,
        "not an image file",
        {},
    ),
    (
        "eval: openpi server down",
        [
            "eval",
            "--tasks",
            "R1",
            *FAST,
            "--stages",
            "baseline",
            "--policy",
            "openpi",
            "--policy-port",
            "{port}",
            "--policy-connect-tries",
            "1",
            "--out",
            "{tmp}/openpi",
        ],
        1,
        "every episode ended in error",
        {},
    ),
    (
        "run: openpi server down",
        [
            "run",
            "--task",
            "R1",
            "--max-steps",
            "5",
            "--stage",
            "baseline",
            "--policy",
            "openpi",
            "--policy-port",
            "{port}",
            "--policy-connect-tries",
            "1",
            "--out",
            "{tmp}/openpi_run",
        ],
        1,
        "every episode ended in error",
        {},
    ),
    # generated --SECTION.FIELD flags and --config files (issue 11; tests/test_cli_config.py has more)
    (
        "knob not a number",
        ["eval", "--adaptor.zeta", "abc"],
        2,
        "argument --adaptor.zeta: expected a finite",
        {},
    ),
    (
        "knob bad choice",
        ["run", "--task", "R1", "--adaptor.approach.gate", "radar"],
        2,
        "expected one of",
        {},
    ),
    (
        "knob fails its config's check",
        ["eval", *FAST, "--adaptor.alpha-soft-threshold-n", "40", "--out", "{tmp}/o"],
        2,
        "got 40 N with a 30 N limit (set by --adaptor.alpha-soft-threshold-n)",
        {},
    ),
    (
        "shorthand and knob disagree",
        ["run", "--task", "R1", "--force-limit", "20", "--adaptor.force-limit-n", "25", "--out", "{tmp}/o"],
        2,
        "--force-limit 20 and --adaptor.force-limit-n 25 set adaptor.force_limit_n differently",
        {},
    ),
    ("run with a task list", ["run", "--tasks", "R1,R2", "--out", "{tmp}/o"], 2, "run takes one task", {}),
    (
        "config missing",
        ["eval", *FAST, "--config", "{tmp}/nope.toml"],
        2,
        "{tmp}/nope.toml: no such file",
        {},
    ),
    (
        "config not TOML",
        ["run", "--task", "R1", "--config", "{tmp}/a_file.txt", "--out", "{tmp}/o"],
        2,
        "--config {tmp}/a_file.txt: invalid TOML",
        {},
    ),
    (
        "config JSON broken",
        ["eval", *FAST, "--config", "{tmp}/broken.json", "--out", "{tmp}/o"],
        2,
        "--config {tmp}/broken.json: invalid JSON at line 2 column 27",
        {},
    ),
    (
        "config a results file without one",
        ["run", "--task", "R1", "--config", "{tmp}/no_advice.json", "--out", "{tmp}/o"],
        2,
        "its meta holds no 'config'",
        {},
    ),
    ("config binary", ["eval", *FAST, "--config", "{tmp}/cam.png"], 2, "cam.png: not a text file", {}),
    (
        "eval: openai coach, nothing listening",
        [
            "eval",
            "--tasks",
            "R1",
            "--episodes",
            "1",
            "--max-steps",
            "25",
            "--workers",
            "1",
            "--no-plots",
            "--stages",
            "adaptor",
            "--coach",
            "openai",
            "--coach-base-url",
            "http://127.0.0.1:{port}/v1",
            "--coach-timeout",
            "1",
            "--out",
            "{tmp}/coach_down",
        ],
        1,
        "the coach never answered",
        {},
    ),
]


def _progress(line: str) -> bool:
    """eval's progress line on stderr (evaluation/progress.py), not an error line."""
    return re.match(r"eval \d+/\d+ \(\d+%\)", line) is not None


@pytest.mark.parametrize(("argv", "code", "phrase", "env"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_user_error_is_one_line(work: Path, argv: list[str], code: int, phrase: str, env: dict) -> None:
    port = str(_free_port())
    args = [a.replace("{tmp}", str(work)).replace("{port}", port) for a in argv]
    phrase = phrase.replace("{tmp}", str(work))
    proc = _cli(*args, env=env)
    assert proc.returncode == code, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip() and not _progress(line)]
    errors = [line for line in lines if line.startswith("compliantvla")]
    assert errors and any(phrase in line for line in errors), proc.stderr
    # only error lines on stderr, nothing wrapped onto a second line: one line, or for episodes in
    # error one per distinct reason and the verdict
    assert lines == errors, proc.stderr
    assert len(errors) == (2 if "every episode" in phrase else 1), proc.stderr


def test_episode_errors_name_the_reason(work: Path) -> None:
    """Every episode in error: each distinct reason once, with task, stage and seed; the plots of
    episodes that never stepped are skipped (in eval and in plot), not a "trace is empty" error."""
    port = str(_free_port())
    proc = _cli(
        *("eval", "--tasks", "R1", "--episodes", "2", "--max-steps", "5", "--workers", "1"),
        *("--policy", "openpi", "--policy-port", port, "--policy-connect-tries", "1"),
        *("--out", str(work / "openpi2")),
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if not _progress(line)]
    assert len(lines) == 2, proc.stderr  # one reason (4 episodes), then the verdict
    assert lines[0].startswith(
        "compliantvla eval: error in R1 baseline seed 0 (and 3 more episodes): policy: "
    )
    assert f"no policy server at ws://127.0.0.1:{port}" in lines[0]
    assert lines[1] == "compliantvla eval: every episode ended in error"
    assert (work / "openpi2" / "plots" / "outcomes.png").exists()
    replot = _cli("plot", str(work / "openpi2"))
    assert replot.returncode == 0 and replot.stderr == "", replot.stderr


def test_debug_shows_the_traceback(work: Path) -> None:
    plain = _cli("plot", str(work / "nope"))
    debug = _cli("plot", str(work / "nope"), "--debug")
    by_env = _cli("plot", str(work / "nope"), env={"COMPLIANTVLA_DEBUG": "1"})
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    assert debug.returncode == 1 and "Traceback" in debug.stderr and "UserError" in debug.stderr
    assert by_env.returncode == 1 and "Traceback" in by_env.stderr


@pytest.fixture(scope="module")
def r2_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    """A short ``run`` at a 15 N limit (under the old fixed 20 N soft threshold): frames.npz for the
    coach examples, and its printed line."""
    out = tmp_path_factory.mktemp("r2_run") / "r2"
    proc = _cli("run", "--task", "R2", "--max-steps", "11", "--force-limit", "15", "--out", str(out))
    return out, proc


def test_run_prints_both_verdicts_at_a_low_force_limit(
    r2_run: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, proc = r2_run
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    line = proc.stdout.strip().splitlines()[-1]
    assert line.startswith("R2 adaptor seed 0: timeout"), line
    assert re.search(
        r"force verdicts at 15 N: env\* (ok|VIOLATION) \(peak \|F\| [\d.]+ N, \d+ samples over\), "
        r"physics (ok|VIOLATION) \(peak",
        line,
    ), line
    record = json.loads((out / "episode.json").read_text())["episode"]
    assert record["outcome"] == "timeout" and record["steps"] == 11
    assert (out / "frames.npz").exists() and (out / "force_stiffness.png").exists()


def _readme_coach_commands() -> list[list[str]]:
    """The ``compliantvla coach --backend openai`` commands of the README's "Plug in a real VLM"."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Plug in a real VLM", 1)[1].split("\n## ", 1)[0]
    joined = re.sub(r"\\\n\s*", " ", section)
    cmds = [line.split("#", 1)[0].strip() for line in joined.splitlines()]
    return [shlex.split(c) for c in cmds if c.startswith("compliantvla coach --backend openai")]


def test_readme_coach_examples_run_against_a_fake_server(
    tmp_path: Path, r2_run: tuple[Path, subprocess.CompletedProcess]
) -> None:
    frames_dir, _ = r2_run
    commands = _readme_coach_commands()
    assert len(commands) == 3  # OpenAI, vLLM, Ollama
    answers = {
        "phase": Reply(json.dumps({"phase": "Contact", "reason": "fake phase"})),
        "impedance": Reply(json.dumps({"K": [500, 500, 400], "reason": "fake K"})),
        "combined": Reply(json.dumps({"phase": "Contact", "K": [500, 500, 400], "reason": "fake"})),
    }
    with server_process(script_to_json(default=answers), tmp_path) as (url, log):
        for cmd in commands:
            args = cmd[1:]
            if "--base-url" in args:  # the README's local server -> the fake one
                args[args.index("--base-url") + 1] = url
            else:  # api.openai.com -> the fake one, with a key in the variable the README exports
                args += ["--base-url", url]
            args[args.index("--frames") + 1] = str(frames_dir / "frames.npz")
            proc = _cli(*args, env={"OPENAI_API_KEY": "sk-test"})
            assert proc.returncode == 0 and "Traceback" not in proc.stderr, (cmd, proc.stderr)
            reply = json.loads(proc.stdout)
            assert reply["phase"] == "Contact" and reply["stiffness_n_per_m"] == [500.0, 500.0, 400.0]
        requests = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(requests) == 6 and all(r["images"] == 2 for r in requests)  # two-step x 3
