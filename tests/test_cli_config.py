"""The generated config flags and ``--config`` files of ``eval``/``run`` (issue 11, item 4).

Most tests build the configs from a command line without running anything
(``cli.configs_from_argv``); one ``run`` and one ``eval`` check the effective config in the results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import typing
from pathlib import Path

import pytest

from compliantvla.adaptor import AdaptorConfig
from compliantvla.cli import configs_from_argv, main, parse_args
from compliantvla.coach.factory import CoachSpec
from compliantvla.coach.vlm import VLMCoachConfig
from compliantvla.config_cli import _leaf_type, config_meta, knobs, unsupported_fields
from compliantvla.evaluation.protocol import ProtocolConfig
from compliantvla.evaluation.report import to_jsonable
from compliantvla.motion import ApproachConfig, MotionConfig
from compliantvla.policies.chunking import ChunkingConfig
from compliantvla.policies.factory import PolicySpec
from compliantvla.tasks import TASK_IDS

ROOTS = {"adaptor": AdaptorConfig, "protocol": ProtocolConfig, "coach": CoachSpec, "policy": PolicySpec}


def _leaf_keys(cls: type, prefix: str) -> list[str]:
    """Every scalar field below ``cls``, as dotted keys (ProtocolConfig.adaptor is its own section)."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            if hint is not AdaptorConfig or cls is not ProtocolConfig:
                out += _leaf_keys(hint, f"{prefix}.{f.name}")
        else:
            out.append(f"{prefix}.{f.name}")
    return out


ALL_KEYS = [key for name, cls in ROOTS.items() for key in _leaf_keys(cls, name)]


def _options(cmd: str) -> set[str]:
    args = parse_args([cmd, "--task", "R1"] if cmd == "run" else [cmd])
    return {opt for action in args.subparser._actions for opt in action.option_strings}


def test_every_config_field_has_a_flag_in_eval_and_run() -> None:
    """A new knob on any of the configs gets a flag (and a file key) without touching the CLI."""
    assert unsupported_fields() == ()
    assert sorted(knobs()) == sorted(ALL_KEYS)
    assert len(ALL_KEYS) > 80
    for cmd in ("eval", "run"):
        options = _options(cmd)
        missing = [k for k in ALL_KEYS if "--" + k.replace("_", "-") not in options]
        assert not missing, (cmd, missing)


def test_every_vlm_coach_knob_is_on_coach_spec_with_its_default() -> None:
    """Each VLMCoachConfig field is a CoachSpec field (so a ``--coach.*`` flag and a config key),
    with the same default where CoachSpec does not defer to it with None; build_coach passes it on."""
    from compliantvla.coach.factory import build_coach

    hints = typing.get_type_hints(VLMCoachConfig)
    assert all(_leaf_type(hints[f.name]) is not None for f in dataclasses.fields(VLMCoachConfig))
    spec_fields = {f.name: f for f in dataclasses.fields(CoachSpec)}
    deferred = {"base_url", "model", "timeout_s"}  # None in CoachSpec: VLMCoachConfig's default
    for f in dataclasses.fields(VLMCoachConfig):
        assert f.name in spec_fields, f"CoachSpec lacks VLMCoachConfig.{f.name}"
        if f.name not in deferred:
            assert spec_fields[f.name].default == f.default, f.name
    coach = build_coach(
        CoachSpec(kind="openai", base_url="http://127.0.0.1:9/v1", temperature=0.7, detail="high")
    )
    assert coach.config.temperature == 0.7 and coach.config.detail == "high"
    assert dataclasses.replace(coach.config, temperature=0.0, detail="low") == VLMCoachConfig(
        base_url="http://127.0.0.1:9/v1"
    )


# --- behaviour unchanged: the configs the hand-written CLI built before issue 11 -----------------


def _legacy(args: argparse.Namespace) -> tuple[ProtocolConfig, CoachSpec, PolicySpec]:
    """The builders of cli.py before the generated flags (``_protocol``, ``_coach_spec``,
    ``_policy_spec``), verbatim but for the imports."""
    ChunkingConfig(
        replan_steps=args.replan_steps, lookahead_steps=args.lookahead_steps, blend_steps=args.blend_steps
    )
    protocol = ProtocolConfig(
        force_limit_n=args.force_limit,
        violation_rate=args.violation_rate,
        replan_steps=args.replan_steps,
        lookahead_steps=args.lookahead_steps,
        blend_steps=args.blend_steps,
        max_env_steps=args.max_steps,
        frame_every_steps=getattr(args, "frames_every", 0),
        realtime=args.realtime,
        impedance_range_n_per_m=args.impedance_range,
        adaptor=AdaptorConfig(
            force_limit_n=args.force_limit,
            coach_period_s=args.coach_period,
            coach_timeout_s=args.coach_timeout,
            coach_grace_s=args.coach_grace,
            motion=MotionConfig(enabled=args.motion_target, feedforward=args.feedforward),
            approach=ApproachConfig(
                enabled=args.approach_limit is not None, gate=args.approach_limit or "command"
            ),
        ),
    )
    coach = CoachSpec(
        kind=args.coach,
        base_url=args.coach_base_url,
        model=args.coach_model,
        api_key_env=args.coach_api_key_env,
        mode=args.coach_mode,
        timeout_s=args.coach_timeout,
        replay_path=args.coach_replay,
    )
    policy = PolicySpec.parse(
        args.policy,
        host=args.policy_host,
        port=args.policy_port,
        api_key_env=args.policy_api_key_env,
        replay_path=args.policy_replay,
        connect_tries=args.policy_connect_tries,
    )
    return protocol, coach, policy


HAND_WRITTEN = [
    ["eval"],
    ["run", "--task", "R2"],
    ["eval", "--tasks", "R1", "--force-limit", "20", "--coach-timeout", "3", "--approach-limit"],
    [
        *("eval", "--motion-target", "--feedforward", "--impedance-range", "400,600", "--replan-steps", "4"),
        *("--lookahead-steps", "0", "--blend-steps", "2", "--max-steps", "50", "--realtime"),
        *("--violation-rate", "physics", "--coach", "rules", "--coach-period", "1.0", "--coach-grace", "3"),
    ],
    [
        *("run", "--task", "R1", "--frames-every", "0", "--approach-limit", "proximity", "--policy"),
        *("openpi", "--policy-host", "gpu", "--policy-port", "9000", "--policy-connect-tries", "2"),
        *("--coach", "openai", "--coach-base-url", "http://x:1/v1", "--coach-model", "m", "--coach-mode"),
        "combined",
    ],
    ["run", "--task", "R1", "--policy", "os:getcwd", "--coach-api-key-env", "SOME_VAR"],
]


@pytest.mark.parametrize("argv", HAND_WRITTEN, ids=lambda a: " ".join(a)[:60])
def test_hand_written_flags_build_what_they_built_before(argv: list[str]) -> None:
    protocol, coach, policy = _legacy(parse_args(argv))
    cfgs = configs_from_argv(argv)
    assert cfgs.protocol == protocol and cfgs.coach == coach and cfgs.policy == policy


# --- flags -> values -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flags", "key", "expected"),
    [
        (["--adaptor.alpha-min", "0.3"], "adaptor.alpha_min", 0.3),
        (["--adaptor.alpha-mode", "norm"], "adaptor.alpha_mode", "norm"),
        (["--adaptor.energy-tank", "false"], "adaptor.energy_tank", False),
        (["--adaptor.scale-in-contact"], "adaptor.scale_in_contact", True),  # bare bool: true
        (["--adaptor.alpha-soft-threshold-n", "12.5"], "adaptor.alpha_soft_threshold_n", 12.5),
        (["--adaptor.alpha-soft-threshold-n", "none"], "adaptor.alpha_soft_threshold_n", None),
        (["--adaptor.approach.gate", "proximity"], "adaptor.approach.gate", "proximity"),
        (["--adaptor.limits.stiffness-max-n-per-m", "2000"], "adaptor.limits.stiffness_max_n_per_m", 2000.0),
        (
            ["--adaptor.controller.torque-limit-nm", "80,80,80,80,10,10,10"],
            "adaptor.controller.torque_limit_nm",
            (80.0, 80.0, 80.0, 80.0, 10.0, 10.0, 10.0),
        ),
        (
            ["--adaptor.controller.torque-rate-limit-nm-per-tick", "0.5"],
            "adaptor.controller.torque_rate_limit_nm_per_tick",
            0.5,
        ),
        (["--protocol.hold-on-error-s", "0.25"], "protocol.hold_on_error_s", 0.25),
        (["--protocol.consecutive-violations", "5"], "protocol.consecutive_violations", 5),
        (["--protocol.lookahead-steps", "none"], "protocol.lookahead_steps", None),
        (
            ["--protocol.impedance-range-n-per-m", "400,600"],
            "protocol.impedance_range_n_per_m",
            (400.0, 600.0),
        ),
        (["--coach.kind", "rules"], "coach.kind", "rules"),
        (["--coach.timeout-s", "none"], "coach.timeout_s", None),
        (["--policy.timeout-s", "30"], "policy.timeout_s", 30.0),
        (["--policy.port", "9001"], "policy.port", 9001),
    ],
)
def test_a_flag_sets_its_knob(flags: list[str], key: str, expected: object) -> None:
    meta = config_meta(configs_from_argv(["eval", *flags]))
    section, *path = key.split(".")
    value = meta[section]
    for name in path:
        value = value[name]
    assert value == expected and type(value) is type(expected)


def test_a_shorthand_and_its_knob_agree_or_fail() -> None:
    cfgs = configs_from_argv(["eval", "--force-limit", "20", "--adaptor.force-limit-n", "20"])
    assert cfgs.protocol.force_limit_n == cfgs.adaptor.force_limit_n == 20.0
    # only the adaptor's limit: the verdict stays at 30 N
    cfgs = configs_from_argv(["eval", "--adaptor.force-limit-n", "25"])
    assert (cfgs.protocol.force_limit_n, cfgs.adaptor.force_limit_n) == (30.0, 25.0)
    with pytest.raises(ValueError, match=re.escape("--force-limit 20 and --adaptor.force-limit-n 25 set")):
        configs_from_argv(["eval", "--force-limit", "20", "--adaptor.force-limit-n", "25"])
    with pytest.raises(
        ValueError, match=re.escape("--approach-limit command and --adaptor.approach.gate proximity")
    ):
        configs_from_argv(["eval", "--approach-limit", "--adaptor.approach.gate", "proximity"])


def test_task_and_tasks_in_both_subcommands() -> None:
    assert parse_args(["eval", "--task", "R2,T1"]).tasks == "R2,T1"
    assert parse_args(["run", "--tasks", "R2"]).task == "R2"


def test_coach_and_serve_take_the_eval_flag_names() -> None:
    coach = parse_args(
        [
            *("coach", "--coach", "rules", "--coach-model", "m", "--coach-timeout", "3", "--instruction"),
            *("x", "--force", "0,0,0", "--coach-mode", "combined", "--coach-base-url", "http://h/v1"),
        ]
    )
    assert (coach.backend, coach.model, coach.timeout, coach.mode, coach.base_url) == (
        "rules",
        "m",
        3.0,
        "combined",
        "http://h/v1",
    )
    serve = parse_args(["serve", "--policy", "a:b", "--policy-port", "9000", "--policy-host", "0.0.0.0"])
    assert (serve.port, serve.host) == (9000, "0.0.0.0")


def test_help_groups_the_knobs_with_defaults_and_units(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["eval", "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for group in (
        "adaptor:",
        "adaptor.limits:",
        "adaptor.controller:",
        "adaptor.motion:",
        "adaptor.approach:",
    ):
        assert f" {group} " in text, group
    assert " protocol: " in text and " coach: " in text and " policy: " in text
    assert "--adaptor.approach.gate {command,proximity}" in text
    assert 'commanded speeds below this are "approaching" [m/s] (default: 0.15)' in text
    assert "--coach.timeout-s FLOAT|none" in text and "(default: 5) (also set by --coach-timeout)" in text
    assert ", ".join(TASK_IDS) in text


# --- config files --------------------------------------------------------------------------------

TOML = """
[adaptor]
alpha_min = 0.3
coach-period-s = 1.0            # a hyphen works too

[adaptor.approach]
enabled = true
gate = "proximity"

[adaptor.controller]
torque_limit_nm = [80, 80, 80, 80, 10, 10, 10]

[protocol]
hold_on_error_s = 0.25
frame_every_steps = 0
impedance_range_n_per_m = [400, 600]

[coach]
kind = "rules"
"""


def test_a_config_file_sets_knobs_and_flags_override_it(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    c = configs_from_argv(["run", "--task", "R2", "--config", str(cfg)])
    assert c.adaptor.alpha_min == 0.3 and c.adaptor.coach_period_s == 1.0
    assert c.adaptor.approach.enabled and c.adaptor.approach.gate == "proximity"
    assert c.adaptor.controller.torque_limit_nm == (80.0, 80.0, 80.0, 80.0, 10.0, 10.0, 10.0)
    assert c.protocol.frame_every_steps == 0 and c.protocol.impedance_range_n_per_m == (400.0, 600.0)
    assert c.coach.kind == "rules" and c.adaptor.alpha_mode == "axis"  # untouched knobs: defaults
    # a flag given overrides the file, even at its default value
    c = configs_from_argv(
        [
            *("run", "--task", "R2", "--config", str(cfg), "--adaptor.alpha-min", "0.5"),
            *("--coach-period", "0.5", "--frames-every", "10", "--coach", "offline"),
        ]
    )
    assert c.adaptor.alpha_min == 0.5 and c.adaptor.coach_period_s == 0.5
    assert c.protocol.frame_every_steps == 10 and c.coach.kind == "offline"


def test_the_recorded_config_reads_back_to_the_same_config(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    first = configs_from_argv(["eval", "--config", str(cfg), "--force-limit", "25", "--policy", "openpi"])
    recorded = to_jsonable(config_meta(first))
    (tmp_path / "meta.json").write_text(json.dumps(recorded))
    again = configs_from_argv(["eval", "--config", str(tmp_path / "meta.json")])
    assert again == first and to_jsonable(config_meta(again)) == recorded
    # a results file itself: its meta.config
    (tmp_path / "results.json").write_text(json.dumps({"meta": {"config": recorded}, "episodes": []}))
    assert configs_from_argv(["eval", "--config", str(tmp_path / "results.json")]) == first


# (file name, file text or None for no file, phrase of the one-line error)
BAD_FILES = [
    (
        "typo.toml",
        "[adaptor]\nalpha_mn = 0.3\n",
        "unknown key 'adaptor.alpha_mn'; did you mean adaptor.alpha_min",
    ),
    ("table.toml", "[adaptr]\nzeta = 1\n", "unknown key 'adaptr'; did you mean adaptor"),
    ("far.toml", "[adaptor]\nqqq = 1\n", "unknown key 'adaptor.qqq'; [adaptor] takes force_limit_n,"),
    ("type.toml", '[adaptor]\nalpha_min = "low"\n', 'adaptor.alpha_min: expected a finite number, got "low"'),
    (
        "int.toml",
        "[protocol]\nreplan_steps = 2.5\n",
        "protocol.replan_steps: expected a whole number, got 2.5",
    ),
    ("choice.toml", '[adaptor]\nalpha_mode = "max"\n', "expected one of axis, norm"),
    ("len.toml", "[protocol]\nimpedance_range_n_per_m = [1, 2, 3]\n", "expected 2 comma-separated"),
    ("notable.toml", "adaptor = 3\n", "adaptor is a table ([adaptor]), got 3"),
    ("broken.toml", "[adaptor\nzeta = 1\n", "invalid TOML"),
    ("broken.json", '{"adaptor": {"zeta": 1,}}', "invalid JSON at line 1 column 24"),
    ("old.json", '{"meta": {}, "episodes": []}', "its meta holds no 'config'"),
    ("check.toml", "[adaptor]\nalpha_soft_threshold_n = 40\n", "must lie in [0, force_limit_n)"),
    ("missing.toml", None, "no such file"),
]


@pytest.mark.parametrize(("name", "text", "phrase"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_a_bad_config_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, text: str | None, phrase: str
) -> None:
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    code = main(["run", "--task", "R2", "--config", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("compliantvla run: "), err
    assert phrase in err, err
    if name != "check.toml":
        assert str(path) in err  # names the file
    else:
        assert f"(set by {path})" in err
    assert not (tmp_path / "o").exists()  # nothing ran


BAD_FLAGS = [
    (["--adaptor.zeta", "abc"], "argument --adaptor.zeta: expected a finite number, got 'abc'"),
    (["--adaptor.zeta", "inf"], "argument --adaptor.zeta: expected a finite number, got 'inf'"),
    (["--protocol.replan-steps", "2.5"], "argument --protocol.replan-steps: expected a whole number"),
    (["--adaptor.energy-tank", "maybe"], "argument --adaptor.energy-tank: expected true or false"),
    (["--adaptor.approach.gate", "radar"], "argument --adaptor.approach.gate: expected one of command"),
    (["--adaptor.controller.torque-limit-nm", "1,x"], "expected comma-separated finite numbers"),
    (["--protocol.replan-steps", "0"], "replan_steps must be >= 1, got 0 (set by --protocol.replan-steps)"),
    (["--protocol.hold-on-error-s", "-1"], "hold_on_error_s must be >= 0 s, got -1.0 (set by --protocol."),
    (["--adaptor.max-stiffness-scale", "0.5"], "max_stiffness_scale must be >= 1"),
    (["--protocol.force-limit-n", "0"], "--protocol.force-limit-n must be > 0 N, got 0"),
    (["--coach.kind", "replay"], "or results.json) (set by --coach.kind)"),
    (
        ["--force-limit", "20", "--protocol.force-limit-n", "30"],
        "--force-limit 20 and --protocol.force-limit-n 30",
    ),
]


@pytest.mark.parametrize(("flags", "phrase"), BAD_FLAGS, ids=[" ".join(b[0]) for b in BAD_FLAGS])
def test_a_bad_flag_value_is_one_line(
    capsys: pytest.CaptureFixture[str], flags: list[str], phrase: str
) -> None:
    try:
        code = main(["eval", *flags, "--out", "/nonexistent/never"])
    except SystemExit as done:  # argparse's own errors (a value of the wrong type)
        code = done.code
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("compliantvla eval: "), err
    assert phrase in err, err


def test_run_takes_one_task(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["run", "--tasks", "R1,R2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == "compliantvla run: run takes one task, got R1,R2 (eval takes a list: eval --tasks R1,R2)\n"


# --- end to end: the effective config in episode.json and results.json ------------------------------


def test_run_and_eval_record_the_effective_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(TOML)
    out = tmp_path / "run"
    assert main(["run", "--task", "R2", "--max-steps", "10", "--config", str(cfg), "--out", str(out)]) == 0
    meta = json.loads((out / "episode.json").read_text())["meta"]
    config = meta["config"]
    assert config["adaptor"]["alpha_min"] == 0.3 and config["adaptor"]["approach"]["gate"] == "proximity"
    assert config["protocol"]["max_env_steps"] == 10 and config["protocol"]["frame_every_steps"] == 0
    assert config["coach"]["kind"] == meta["coach"] == "rules"
    assert meta["config_file"] == str(cfg) and meta["adaptor_config"]["alpha_min"] == 0.3
    assert set(config) == {"adaptor", "protocol", "coach", "policy"}
    assert not (out / "frames.npz").exists()  # frame_every_steps = 0 from the file
    # the recorded config, read back (the episode.json itself), gives the same config
    again = configs_from_argv(["run", "--task", "R2", "--config", str(out / "episode.json")])
    assert to_jsonable(config_meta(again)) == config

    ev = tmp_path / "eval"
    argv = ["eval", "--tasks", "R2", "--episodes", "1", "--max-steps", "5", "--workers", "1", "--no-plots"]
    assert main([*argv, "--stages", "adaptor", "--config", str(cfg), "--out", str(ev)]) == 0
    results = json.loads((ev / "results.json").read_text())
    assert results["meta"]["config"]["protocol"]["max_env_steps"] == 5
    assert results["meta"]["config"]["adaptor"] == config["adaptor"]
    capsys.readouterr()


def test_the_readme_example_builds(tmp_path: Path) -> None:
    """The README's "Every knob" TOML and its two commands (configs only, nothing runs)."""
    import shlex

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("### Every knob from the command line or a config file", 1)[1].split("\n### ", 1)[0]
    toml = section.split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "knobs.toml").write_text(toml)
    bash = section.split("```bash\n", 1)[1].split("```", 1)[0]
    commands = [shlex.split(line.split("#", 1)[0]) for line in bash.strip().splitlines()]
    assert [c[:2] for c in commands] == [["compliantvla", "eval"], ["compliantvla", "run"]]
    evaluated = configs_from_argv(
        [a.replace("knobs.toml", str(tmp_path / "knobs.toml")) for a in commands[0][1:]]
    )
    assert evaluated.adaptor.alpha_min == 0.25 and evaluated.adaptor.approach.gate == "proximity"
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"meta": {"config": to_jsonable(config_meta(evaluated))}}))
    run = [str(results) if a.endswith("results.json") else a for a in commands[1][1:]]
    assert configs_from_argv(run) == evaluated
