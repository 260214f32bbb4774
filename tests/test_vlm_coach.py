"""VLMCoach against a real local HTTP server speaking the OpenAI chat-completions API.

The server (``tests/fake_openai_server.py``: stdlib ``http.server`` in a thread, 127.0.0.1, port 0)
records every request and answers from a per-test script: good replies, malformed ones, HTTP
errors, a stall past the client timeout and a dropped connection. Nothing here touches the network
beyond localhost.
"""

from __future__ import annotations

import base64
import io
import json
import re
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from PIL import Image

openai = pytest.importorskip("openai")

from compliantvla.coach.base import Advice, Coach, CoachInput, ImpedanceRange, Phase  # noqa: E402
from compliantvla.coach.prompts import (  # noqa: E402
    PLACEHOLDERS,
    PromptError,
    PromptTemplate,
    available_prompts,
    load_prompt,
    prompt_version,
)
from compliantvla.coach.vlm import (  # noqa: E402
    CoachReplyError,
    VLMCoach,
    VLMCoachConfig,
    extract_json_object,
    parse_impedance_reply,
)
from fake_openai_server import Drop, FakeServer, FakeServerState, Reply, Status, start_server  # noqa: E402

RANGE = ImpedanceRange(300.0, 700.0)
FAST_FAIL_S = 2.0  # every failure must surface well within this

# ------------------------------------------------------------------------------------------------
# The fake OpenAI-compatible server (tests/fake_openai_server.py)


@pytest.fixture(scope="module")
def server_url() -> Iterator[tuple[str, FakeServer]]:
    server = start_server()
    yield server.url, server
    server.shutdown()
    server.server_close()


@pytest.fixture
def fake(server_url: tuple[str, FakeServer]) -> FakeServerState:
    state = FakeServerState()
    server_url[1].state = state
    return state


@pytest.fixture
def make_coach(server_url: tuple[str, FakeServer], monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv("COMPLIANTVLA_TEST_KEY", raising=False)

    def _make(**overrides: Any) -> VLMCoach:
        options: dict[str, Any] = {
            "base_url": server_url[0],
            "model": "test-vlm",
            "api_key_env": "COMPLIANTVLA_TEST_KEY",
            "timeout_s": 2.0,
            "image_max_side_px": 32,
        }
        options.update(overrides)
        return VLMCoach(VLMCoachConfig(**options))

    return _make


def _image(rgb: tuple[int, int, int]) -> np.ndarray:
    rng = np.random.default_rng(0)
    noise = rng.integers(-10, 10, size=(48, 64, 3))
    return np.clip(np.array(rgb)[None, None, :] + noise, 0, 255).astype(np.uint8)


def _input(**overrides: Any) -> CoachInput:
    values: dict[str, Any] = {
        "time_s": 1.5,
        "instruction": "wipe the whiteboard and clean the mark",
        "wrench_base_n": np.array([3.25, -1.5, 17.75, 0.125, -0.375, 0.0]),
        "ee_velocity_m_per_s": np.array([0.012, 0.0, -0.004]),
        "gripper_closed": True,
        "commanded_motion_m": np.array([0.004, 0.0, -0.002]),
        "impedance_range": RANGE,
        "images": {"wrist": _image((220, 30, 30)), "overview": _image((30, 30, 220))},
    }
    values.update(overrides)
    return CoachInput(**values)


PHASE_OK = json.dumps({"phase": "Contact", "reason": "pad pressed on the board"})
IMPEDANCE_OK = json.dumps({"K": [350.0, 600.0, 320.0], "D": [52.5, 90.0, 48.0], "reason": "soft along x"})


def _texts(request: dict[str, Any]) -> list[str]:
    return [p["text"] for p in request["body"]["messages"][0]["content"] if p["type"] == "text"]


def _images(request: dict[str, Any]) -> list[str]:
    return [
        p["image_url"]["url"] for p in request["body"]["messages"][0]["content"] if p["type"] == "image_url"
    ]


def _decode(url: str) -> Image.Image:
    prefix = "data:image/jpeg;base64,"
    assert url.startswith(prefix)
    return Image.open(io.BytesIO(base64.b64decode(url[len(prefix) :])))


# ------------------------------------------------------------------------------------------------
# Good replies


def test_two_step_sends_images_and_wrench_and_returns_advice(fake: FakeServerState, make_coach) -> None:
    fake.script = [Reply(PHASE_OK), Reply(IMPEDANCE_OK)]
    coach = make_coach()
    assert isinstance(coach, Coach) and coach.needs_images

    advice = coach.advise(_input())

    assert isinstance(advice, Advice)
    assert advice.phase is Phase.CONTACT
    np.testing.assert_allclose(advice.stiffness_n_per_m, [350.0, 600.0, 320.0])
    np.testing.assert_allclose(advice.damping_ns_per_m, [52.5, 90.0, 48.0])
    assert advice.source == "vlm:test-vlm" and advice.time_s == 1.5 and advice.latency_s > 0
    assert "pad pressed" in advice.reason and "soft along x" in advice.reason
    assert coach.last_prompt_versions == ("phase_v1", "impedance_v1")
    assert coach.last_usage == {
        "prompt_tokens": 200,
        "completion_tokens": 40,
        "total_tokens": 240,
        "requests": 2,
    }
    assert coach.last_call is not None and coach.last_call.error is None

    assert len(fake.requests) == 2
    for request in fake.requests:
        assert request["path"] == "/v1/chat/completions"
        body = request["body"]
        assert body["model"] == "test-vlm" and body["temperature"] == 0.0
        assert body["response_format"]["type"] == "json_schema"
        prompt = "\n".join(_texts(request))
        for number in ("+3.25", "-1.50", "+17.75", "+0.12", "-0.38", "+0.012"):
            assert number in prompt, number
        assert "wipe the whiteboard" in prompt and "closed" in prompt
        assert "Free_motion, Approaching, Contact, Retreat" in prompt
        assert "[300, 700] N/m" in prompt
        assert not re.search(r"\{(" + "|".join(PLACEHOLDERS) + r")\}", prompt)
        urls = _images(request)
        assert len(urls) == 2
        wrist, overview = (_decode(u).convert("RGB") for u in urls)
        assert wrist.size == (32, 24) and overview.size == (32, 24)  # longest side shrunk to 32
        assert np.asarray(wrist)[..., 0].mean() > 150 > np.asarray(wrist)[..., 2].mean()  # red first
        assert np.asarray(overview)[..., 2].mean() > 150 > np.asarray(overview)[..., 0].mean()
    assert "Current phase: Contact" in _texts(fake.requests[1])[0]
    assert fake.requests[0]["body"]["response_format"]["json_schema"]["name"] == "phase_reply"
    assert fake.requests[1]["body"]["response_format"]["json_schema"]["name"] == "impedance_reply"


def test_combined_mode_is_one_request(fake: FakeServerState, make_coach) -> None:
    fake.script = [Reply(json.dumps({"phase": "free-motion", "K": [700, 700, 650], "reason": "moving"}))]
    coach = make_coach(mode="combined")
    advice = coach.advise(_input())
    assert advice.phase is Phase.FREE_MOTION
    np.testing.assert_allclose(advice.damping_ns_per_m, 0.15 * np.array([700, 700, 650]))
    assert len(fake.requests) == 1 and coach.last_prompt_versions == ("combined_v1",)
    assert fake.requests[0]["body"]["response_format"]["json_schema"]["name"] == "combined_reply"
    assert len(_images(fake.requests[0])) == 2


def test_api_key_from_environment_reaches_server_but_nothing_else(
    fake: FakeServerState, make_coach, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake.script = [Reply(PHASE_OK), Reply(IMPEDANCE_OK)]
    monkeypatch.setenv("COMPLIANTVLA_TEST_KEY", "sk-secret-123")
    coach = make_coach()
    advice = coach.advise(_input())
    assert fake.requests[0]["headers"]["authorization"] == "Bearer sk-secret-123"
    for text in (repr(coach), repr(coach.config), repr(advice), repr(coach.last_call)):
        assert "sk-secret-123" not in text


def test_local_server_without_key_gets_placeholder(fake: FakeServerState, make_coach) -> None:
    fake.script = [Reply(PHASE_OK), Reply(IMPEDANCE_OK)]
    make_coach().advise(_input())
    assert fake.requests[0]["headers"]["authorization"] == "Bearer not-needed"


def test_openai_host_without_key_refuses_to_build(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("COMPLIANTVLA_TEST_KEY", raising=False)
    with pytest.raises(ValueError, match="COMPLIANTVLA_TEST_KEY"):
        VLMCoach(VLMCoachConfig(api_key_env="COMPLIANTVLA_TEST_KEY"))


def test_gains_are_clamped_and_damping_kept_in_band(fake: FakeServerState, make_coach) -> None:
    fake.script = [
        Reply(PHASE_OK),
        Reply(json.dumps({"K": [1e9, 50.0, 400.0], "reason": "huge"})),
        Reply(PHASE_OK),
        Reply(json.dumps({"K": [1e9, 50.0, 400.0], "D": [1e8, 0.0, 50.0]})),
    ]
    coach = make_coach()
    advice = coach.advise(_input())
    np.testing.assert_allclose(advice.stiffness_n_per_m, [700.0, 300.0, 400.0])
    np.testing.assert_allclose(advice.damping_ns_per_m, [105.0, 45.0, 60.0])  # 15 % of K
    advice = coach.advise(_input())
    np.testing.assert_allclose(advice.stiffness_n_per_m, [700.0, 300.0, 400.0])
    np.testing.assert_allclose(advice.damping_ns_per_m, [140.0, 30.0, 50.0])  # clamped to 10-20 % of K


def test_tolerant_extraction_through_the_server(fake: FakeServerState, make_coach) -> None:
    fake.script = [
        Reply(
            'Here is my analysis.\n```json\n{"phase": "Approaching", "reason": "close to the board",}\n```'
        ),
        Reply('Sure! The gains are {"K": [500, 650, 450], "D": [60, 80, 55],} as requested.'),
    ]
    advice = make_coach().advise(_input())
    assert advice.phase is Phase.APPROACHING
    np.testing.assert_allclose(advice.stiffness_n_per_m, [500, 650, 450])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"phase": "Contact"}', {"phase": "Contact"}),
        ('```json\n{"phase": "Contact"}\n```', {"phase": "Contact"}),
        ('```\n{"a": [1, 2,],}\n```', {"a": [1, 2]}),
        ('The answer: {"a": "x, }"} -- done', {"a": "x, }"}),
        ('noise {"a": {"b": 1}} more {"c": 2}', {"a": {"b": 1}}),
    ],
)
def test_extract_json_object(text: str, expected: dict[str, Any]) -> None:
    assert extract_json_object(text) == expected


def test_json_schema_refusal_falls_back_and_is_remembered(fake: FakeServerState, make_coach) -> None:
    fake.reject_json_schema = True
    fake.script = [Reply(PHASE_OK), Reply(IMPEDANCE_OK), Reply(PHASE_OK), Reply(IMPEDANCE_OK)]
    coach = make_coach()
    assert coach.advise(_input()).phase is Phase.CONTACT
    assert not coach.json_schema_supported
    assert [("response_format" in r["body"]) for r in fake.requests] == [True, False, False]
    coach.advise(_input())
    assert len(fake.requests) == 5 and all("response_format" not in r["body"] for r in fake.requests[1:])


# ------------------------------------------------------------------------------------------------
# Bad replies: each raises CoachReplyError, quickly


BAD_PHASE_REPLIES = [
    pytest.param(Reply("phase = [Contact]"), "no JSON object", id="invalid-json"),
    pytest.param(Reply('{"reason": "no idea"}'), "phase: Field required", id="missing-phase"),
    pytest.param(Reply('{"phase": "Pushing"}'), "unknown phase 'Pushing'", id="unknown-phase"),
    pytest.param(Reply('{"phase": 3}'), "phase must be a string", id="phase-not-string"),
    pytest.param(Reply(""), "empty", id="empty-content"),
    pytest.param(Reply(None), "empty", id="null-content"),
    pytest.param(Status(429, "rate limited"), "RateLimitError", id="http-429"),
    pytest.param(Status(500, "boom"), "InternalServerError", id="http-500"),
    pytest.param(Drop(), "APIConnectionError", id="dropped-connection"),
]


@pytest.mark.parametrize(("action", "match"), BAD_PHASE_REPLIES)
def test_bad_phase_step_raises(fake: FakeServerState, make_coach, action: Any, match: str) -> None:
    fake.script = [action, Reply(IMPEDANCE_OK)]
    coach = make_coach()
    start = time.monotonic()
    with pytest.raises(CoachReplyError, match=match) as info:
        coach.advise(_input())
    assert time.monotonic() - start < FAST_FAIL_S
    assert len(fake.requests) == 1  # no retries, no second step
    assert info.value.call_info is not None and info.value.call_info.error
    assert coach.last_call is info.value.call_info


BAD_IMPEDANCE_REPLIES = [
    pytest.param('{"K": [400, NaN, 500]}', "K must be finite", id="nan"),
    pytest.param('{"K": [400, -10, 500]}', "K must be positive", id="negative"),
    pytest.param('{"K": [400, 0, 500]}', "K must be positive", id="zero"),
    pytest.param('{"K": [400, 500]}', "list of 3 numbers", id="two-values"),
    pytest.param('{"D": [40, 50, 60]}', "K: Field required", id="missing-k"),
    pytest.param('{"K": [400, 500, 600], "D": [40, -5, 60]}', "D must be non-negative", id="negative-d"),
    pytest.param('{"K": [400, 500, 600], "D": [40, NaN, 60]}', "D must be finite", id="nan-d"),
    pytest.param('{"K": "stiff"}', "list of 3 numbers", id="k-string"),
    pytest.param("I cannot help with that.", "no JSON object", id="prose-only"),
    pytest.param('{"K": [400, 500, 600]', "no JSON object", id="truncated"),
]


@pytest.mark.parametrize(("content", "match"), BAD_IMPEDANCE_REPLIES)
def test_bad_impedance_step_raises(fake: FakeServerState, make_coach, content: str, match: str) -> None:
    fake.script = [Reply(PHASE_OK), Reply(content)]
    coach = make_coach()
    start = time.monotonic()
    with pytest.raises(CoachReplyError, match=match) as info:
        coach.advise(_input())
    assert time.monotonic() - start < FAST_FAIL_S
    assert info.value.raw_reply == content
    assert coach.last_call is not None and coach.last_call.raw_replies == (PHASE_OK, content)
    assert coach.last_prompt_versions == ("phase_v1", "impedance_v1")


@pytest.mark.parametrize(
    ("code", "error_type"),
    [(429, "RateLimitError"), (500, "InternalServerError"), (503, "InternalServerError")],
)
def test_http_errors_keep_the_openai_cause(
    fake: FakeServerState, make_coach, code: int, error_type: str
) -> None:
    fake.script = [Status(code)]
    with pytest.raises(CoachReplyError) as info:
        make_coach().advise(_input())
    assert type(info.value.__cause__).__name__ == error_type
    assert isinstance(info.value.__cause__, openai.APIStatusError)
    assert info.value.__cause__.status_code == code


def test_stall_beyond_timeout_raises_quickly(fake: FakeServerState, make_coach) -> None:
    fake.script = [Reply(PHASE_OK, stall_s=1.0), Reply(IMPEDANCE_OK)]
    coach = make_coach(timeout_s=0.3)
    start = time.monotonic()
    with pytest.raises(CoachReplyError, match="APITimeoutError") as info:
        coach.advise(_input())
    assert time.monotonic() - start < 0.9  # the stall alone is 1 s
    assert isinstance(info.value.__cause__, openai.APITimeoutError)


def test_timeout_is_a_budget_for_both_steps(fake: FakeServerState, make_coach) -> None:
    # each step alone fits the 0.8 s timeout; both together do not
    fake.script = [Reply(PHASE_OK, stall_s=0.5), Reply(IMPEDANCE_OK, stall_s=0.5)]
    coach = make_coach(timeout_s=0.8)
    start = time.monotonic()
    with pytest.raises(CoachReplyError, match="impedance request failed"):
        coach.advise(_input())
    assert time.monotonic() - start < 1.0  # per-request timeouts: both steps would succeed
    assert len(fake.requests) == 2


def test_dropped_connection_is_a_connection_error(fake: FakeServerState, make_coach) -> None:
    fake.script = [Drop()]
    with pytest.raises(CoachReplyError) as info:
        make_coach().advise(_input())
    assert isinstance(info.value.__cause__, openai.APIConnectionError)


def test_missing_images_raise_before_any_request(fake: FakeServerState, make_coach) -> None:
    with pytest.raises(ValueError, match="overview"):
        make_coach().advise(_input(images={"wrist": _image((0, 0, 0))}))
    assert fake.requests == []


def test_parse_impedance_reply_keeps_optional_damping() -> None:
    assert parse_impedance_reply('{"K": [1, 2, 3]}').damping_ns_per_m is None
    assert parse_impedance_reply('{"k": {"kx": 1, "ky": 2, "kz": 3}}').stiffness_n_per_m == (1.0, 2.0, 3.0)


# ------------------------------------------------------------------------------------------------
# Prompts


def test_packaged_prompts_have_versions_and_render_completely() -> None:
    assert {"phase_v1", "impedance_v1", "combined_v1"} <= set(available_prompts())
    inp = _input()
    for name in ("phase_v1", "impedance_v1", "combined_v1"):
        template = load_prompt(name)
        assert template.version == name == prompt_version(name)
        assert not template.text.startswith("# version")
        text = template.render(inp, Phase.CONTACT)
        assert not re.search(r"\{[a-z_]+\}", text), name
        assert '"reason"' in text and "JSON" in text
    impedance = load_prompt("impedance_v1").text
    for rule in (
        "Free_motion: highest",
        "Approaching: medium",
        "Contact: lowest",
        "Retreat: medium",
        "10-20%",
    ):
        assert rule in impedance


def test_prompt_errors() -> None:
    with pytest.raises(PromptError, match="needs a phase"):
        load_prompt("impedance_v1").render(_input())
    with pytest.raises(PromptError, match="unknown placeholders"):
        PromptTemplate.from_text("bad", "# version: bad_v1\nforce {force_newtons}\n")
    with pytest.raises(PromptError, match="version"):
        PromptTemplate.from_text("bad", "no version line\n")
    with pytest.raises(PromptError, match="no packaged prompt"):
        load_prompt("does_not_exist_v9")
