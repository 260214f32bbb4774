"""VLMCoach: a vision-language model as the impedance coach, over any OpenAI-compatible server.

One code path serves OpenAI (``gpt-4o-mini``, the paper's model), vLLM, Ollama, LM Studio and
llama.cpp: they all speak the chat-completions API, so only ``VLMCoachConfig.base_url`` and ``model``
change. ``openai`` is imported when a ``VLMCoach`` is constructed, not when this module is imported,
so ``CoachReplyError`` and the reply parsers work without it.

What one ``advise`` call sends (per request): the rendered prompt text (``coach.prompts``: the
instruction, the wrench, the EE velocity, the gripper state, the commanded motion, the phase list and
the impedance range), then the wrist and the overview image (``inp.images["wrist"]``,
``inp.images["overview"]``, HxWx3 uint8) as JPEG data URLs.

Modes (``VLMCoachConfig.mode``, validated against ``MODES``):

- ``"two_step"`` (default, the paper): the phase prompt (``phase_v1``) names the phase; the
  impedance prompt (``impedance_v1``) gets that phase injected and returns K and D. Two requests.
- ``"combined"``: one request (``combined_v1``) returns phase, K and D together; half the latency.

Reply formats (JSON objects; the model is asked for exactly these):

- phase: ``{"phase": "Contact", "reason": "..."}``
- impedance: ``{"K": [kx, ky, kz], "D": [dx, dy, dz], "reason": "..."}`` with K in N/m and D in
  N s/m; ``D`` may be missing.
- combined: both sets of keys in one object.

Validation (any failure raises ``CoachReplyError``, never returns a half-valid Advice):

- the phase must name one of the four phases; case, spaces and hyphens are forgiven
  (``"free-motion"`` -> ``Free_motion``), anything else (``"Grasping"``) is rejected;
- K must be three finite numbers > 0; D, if given, three finite numbers >= 0;
- K is clamped to ``CoachInput.impedance_range``; D, when missing, is 15 % of the clamped K, and
  when given, it is clamped per axis to the paper's 10-20 % band of the clamped K (so a clamped
  1e9 N/m does not leave a 1e8 N s/m damping behind). The controller recomputes its own
  critically damped D from K (SPEC section 2); the coach's D is advisory.
- the reply text may wrap the object in a code fence or prose, or leave a trailing comma: see
  ``extract_json_object``. Transport failures (HTTP 4xx/5xx, timeouts, dropped connections) are
  ``openai`` errors; they are wrapped in ``CoachReplyError`` with the original as ``__cause__``.

Structured output: with ``use_json_schema`` the request carries ``response_format`` of type
``json_schema`` (strict). A server that answers 400/422 naming ``response_format``/``json_schema``
is remembered as not supporting it: the same request is retried once without it, and later
requests go without it, relying on tolerant extraction.

Time budget: ``timeout_s`` bounds one whole ``advise`` call; in two-step mode the second request
gets what the first left. The SDK never retries (``max_retries=0``): the runner decides.

What the runner can read after a call (``Advice`` has no field for it):
``VLMCoach.last_call`` (a ``VLMCallInfo``: prompt versions, token usage, raw replies, latency),
and the shorthands ``last_usage`` and ``last_prompt_versions``. They are replaced at the end of
every ``advise``, also a failed one (then ``error`` is set, and the same info rides on the raised
``CoachReplyError.call_info``). With several threads calling one coach, use ``advise_with_info``.

The API key is read from the environment variable named by ``api_key_env`` when the coach is built;
it is never stored in the config, in results or in logs. Where it goes (``route_api_key``): with
``api_key_env`` unset (None, the default) the key in ``OPENAI_API_KEY`` goes to api.openai.com only;
any other base URL gets the placeholder ``"not-needed"``, so pointing the coach at a vLLM/Ollama
host (or a typo'd one) does not hand it your OpenAI key. To send a key to another server, name its
variable explicitly (``--coach-api-key-env VAR``; ``VAR`` may be ``OPENAI_API_KEY``). A key about
to travel over plain ``http://`` to a host that is not this machine (loopback) is sent, after one
warning line in the log (once per process and host).
"""

from __future__ import annotations

import base64
import io
import ipaddress
import json
import logging
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlparse

import numpy as np
from PIL import Image
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError, field_validator

from compliantvla.coach.base import PHASES, Advice, CoachInput, Phase
from compliantvla.coach.prompts import PromptTemplate, load_prompt
from compliantvla.formats import COACH_MODES, ImpedanceRange

logger = logging.getLogger(__name__)

MODES: frozenset[str] = frozenset(COACH_MODES)
DETAILS: frozenset[str] = frozenset({"low", "high", "auto"})
IMAGE_KEYS: tuple[str, ...] = ("wrist", "overview")  # sent in this order
DEFAULT_DAMPING_FRACTION = 0.15  # D = 0.15 K when the model gives no D
DAMPING_FRACTION_BAND: tuple[float, float] = (0.10, 0.20)  # the paper's "D 10-20 % of K"
LOCAL_API_KEY_PLACEHOLDER = "not-needed"  # sent to servers that need no key
OPENAI_HOSTS: frozenset[str] = frozenset({"api.openai.com"})
DEFAULT_API_KEY_ENV = "OPENAI_API_KEY"  # read when api_key_env is None, for OPENAI_HOSTS only
_IMAGE_LABELS = {"wrist": "Image 1, wrist camera:", "overview": "Image 2, overview camera:"}


class CoachReplyError(RuntimeError):
    """A coach request failed or its reply was unusable; the runner keeps its last valid advice.

    ``raw_reply`` is the model's text when there was one; ``call_info`` the ``VLMCallInfo`` of the
    failed call (set by ``VLMCoach``). Transport errors keep the ``openai`` exception as
    ``__cause__`` (``APITimeoutError``, ``APIConnectionError``, ``RateLimitError``, ...).
    """

    def __init__(self, message: str, *, raw_reply: str | None = None) -> None:
        super().__init__(message)
        self.raw_reply = raw_reply
        self.call_info: VLMCallInfo | None = None


# --------------------------------------------------------------------------------------------------
# Reply models and parsing (no openai needed)


def normalize_phase(value: Any) -> Phase:
    """Map a model's phase name onto ``Phase``, forgiving case, spaces, hyphens and underscores."""
    if isinstance(value, Phase):
        return value
    if not isinstance(value, str):
        raise ValueError(f"phase must be a string, got {value!r}")
    key = re.sub(r"[^a-z]", "", value.lower())
    for phase in PHASES:
        if key == re.sub(r"[^a-z]", "", phase.value.lower()):
            return phase
    raise ValueError(f"unknown phase {value!r}; expected one of {[p.value for p in PHASES]}")


def _gain_triplet(value: Any, what: str) -> tuple[float, float, float]:
    """Three finite floats from a list ``[x, y, z]`` or a mapping with x/y/z keys (``kx`` also)."""
    if isinstance(value, Mapping):
        by_axis = {re.sub(r"^[kd]_?", "", str(k).lower()): v for k, v in value.items()}
        if not all(axis in by_axis for axis in "xyz"):
            raise ValueError(f"{what} must have x, y, z entries, got {value!r}")
        value = [by_axis[axis] for axis in "xyz"]
    if isinstance(value, str | bytes) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"{what} must be a list of 3 numbers, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, bool) or not isinstance(item, int | float | str):
            raise ValueError(f"{what} must be a list of 3 numbers, got {value!r}")
        try:
            number = float(item)
        except OverflowError:  # an int beyond float range (JSON allows 400 digits): not finite
            raise ValueError(f"{what} must be finite, got {value!r}") from None
        except ValueError:
            raise ValueError(f"{what} must be a list of 3 numbers, got {value!r}") from None
        if not np.isfinite(number):
            raise ValueError(f"{what} must be finite, got {value!r}")
        out.append(number)
    return (out[0], out[1], out[2])


class _ReplyModel(BaseModel):
    model_config = ConfigDict(populate_by_name=True, extra="ignore", frozen=True)

    @field_validator("reason", mode="before", check_fields=False)
    @classmethod
    def _reason_to_str(cls, value: Any) -> str:
        return "" if value is None else str(value).strip()


class PhaseReply(_ReplyModel):
    """The phase step's reply: ``{"phase": ..., "reason": ...}``."""

    phase: Phase
    reason: str = ""

    @field_validator("phase", mode="before")
    @classmethod
    def _phase(cls, value: Any) -> Phase:
        return normalize_phase(value)


class ImpedanceReply(_ReplyModel):
    """The impedance step's reply: ``{"K": [3] N/m, "D": [3] N s/m (optional), "reason": ...}``."""

    stiffness_n_per_m: tuple[float, float, float] = Field(
        validation_alias=AliasChoices("K", "k", "stiffness", "stiffness_n_per_m")
    )
    damping_ns_per_m: tuple[float, float, float] | None = Field(
        default=None, validation_alias=AliasChoices("D", "d", "damping", "damping_ns_per_m")
    )
    reason: str = ""

    @field_validator("stiffness_n_per_m", mode="before")
    @classmethod
    def _stiffness(cls, value: Any) -> tuple[float, float, float]:
        k = _gain_triplet(value, "K")
        if min(k) <= 0:
            raise ValueError(f"K must be positive, got {list(k)}")
        return k

    @field_validator("damping_ns_per_m", mode="before")
    @classmethod
    def _damping(cls, value: Any) -> tuple[float, float, float] | None:
        if value is None:
            return None
        d = _gain_triplet(value, "D")
        if min(d) < 0:
            raise ValueError(f"D must be non-negative, got {list(d)}")
        return d


class CombinedReply(ImpedanceReply, PhaseReply):
    """The combined mode's reply: phase, K, D and reason in one object."""


def _strip_trailing_commas(text: str) -> str:
    """Drop commas that directly precede ``}`` or ``]`` (outside strings)."""
    out: list[str] = []
    in_string = escaped = False
    for i, char in enumerate(text):
        if in_string:
            out.append(char)
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
            continue
        if char == '"':
            in_string = True
        elif char == ",":
            rest = text[i + 1 :].lstrip()
            if rest[:1] in ("}", "]"):
                continue
        out.append(char)
    return "".join(out)


def _balanced_objects(text: str) -> list[str]:
    """Every top-level ``{...}`` span in ``text``, in order, respecting JSON strings."""
    spans: list[str] = []
    depth = 0
    start = -1
    in_string = escaped = False
    for i, char in enumerate(text):
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"' and depth > 0:
            in_string = True
        elif char == "{":
            if depth == 0:
                start = i
            depth += 1
        elif char == "}" and depth > 0:
            depth -= 1
            if depth == 0:
                spans.append(text[start : i + 1])
    return spans


_FENCE_RE = re.compile(r"```[A-Za-z0-9_-]*\s*\n?(.*?)```", re.DOTALL)


def extract_json_object(text: str | None) -> dict[str, Any]:
    """The first JSON object in a model's reply, tolerating what chat models add around it.

    Tries, in order: the whole text; the inside of each Markdown code fence; each balanced
    ``{...}`` span in the text. Each candidate is parsed as is, then with trailing commas removed.
    Raises ``CoachReplyError`` if there is no object.
    """
    if text is None or not text.strip():
        raise CoachReplyError("empty reply", raw_reply=text)
    candidates = [text.strip()]
    candidates += [m.group(1).strip() for m in _FENCE_RE.finditer(text)]
    candidates += _balanced_objects(text)
    for candidate in candidates:
        for variant in (candidate, _strip_trailing_commas(candidate)):
            try:
                value = json.loads(variant)
            # ValueError, not only JSONDecodeError: an integer past Python's 4300-digit limit
            except (ValueError, RecursionError):
                continue
            if isinstance(value, dict):
                return value
    snippet = text.strip().replace("\n", " ")
    snippet = snippet if len(snippet) <= 200 else snippet[:200] + "..."
    raise CoachReplyError(f"no JSON object in reply: {snippet!r}", raw_reply=text)


def _format_validation_error(err: ValidationError) -> str:
    parts = []
    for item in err.errors():
        loc = ".".join(str(x) for x in item["loc"]) or "reply"
        msg = str(item["msg"]).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def _parse(model: type[_ReplyModel], text: str | None, what: str) -> Any:
    data = extract_json_object(text)
    try:
        return model.model_validate(data)
    except ValidationError as err:
        message = f"invalid {what} reply: {_format_validation_error(err)}"
        raise CoachReplyError(message, raw_reply=text) from None


def parse_phase_reply(text: str | None) -> PhaseReply:
    """Parse and validate the phase step's reply text; raises ``CoachReplyError``."""
    return _parse(PhaseReply, text, "phase")


def parse_impedance_reply(text: str | None) -> ImpedanceReply:
    """Parse and validate the impedance step's reply text; raises ``CoachReplyError``."""
    return _parse(ImpedanceReply, text, "impedance")


def parse_combined_reply(text: str | None) -> CombinedReply:
    """Parse and validate the combined mode's reply text; raises ``CoachReplyError``."""
    return _parse(CombinedReply, text, "combined")


def final_gains(reply: ImpedanceReply, impedance_range: ImpedanceRange) -> tuple[np.ndarray, np.ndarray]:
    """(K [N/m], D [N s/m]) per axis: K clamped to the range, D 15 % of K or clamped to 10-20 % of K."""
    stiffness_n_per_m = impedance_range.clip(np.asarray(reply.stiffness_n_per_m, dtype=np.float64))
    if reply.damping_ns_per_m is None:
        damping_ns_per_m = DEFAULT_DAMPING_FRACTION * stiffness_n_per_m
    else:
        low, high = DAMPING_FRACTION_BAND
        damping_ns_per_m = np.clip(
            np.asarray(reply.damping_ns_per_m, dtype=np.float64),
            low * stiffness_n_per_m,
            high * stiffness_n_per_m,
        )
    return stiffness_n_per_m, damping_ns_per_m


def reply_json_schema(kind: str) -> dict[str, Any]:
    """The ``response_format`` (strict ``json_schema``) for ``kind`` in {"phase", "impedance", "combined"}."""
    if kind not in ("phase", "impedance", "combined"):
        raise ValueError(f"unknown reply kind {kind!r}")
    triplet = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
    properties: dict[str, Any] = {}
    if kind in ("phase", "combined"):
        properties["phase"] = {"type": "string", "enum": [p.value for p in PHASES]}
    if kind in ("impedance", "combined"):
        properties["K"] = {**triplet, "description": "stiffness [N/m] along x, y, z"}
        properties["D"] = {**triplet, "description": "damping [N s/m] along x, y, z, 10-20% of K"}
    properties["reason"] = {"type": "string"}
    return {
        "type": "json_schema",
        "json_schema": {
            "name": f"{kind}_reply",
            "strict": True,
            "schema": {
                "type": "object",
                "properties": properties,
                "required": list(properties),
                "additionalProperties": False,
            },
        },
    }


# --------------------------------------------------------------------------------------------------
# Images


def encode_image_data_url(image: np.ndarray, *, max_side_px: int | None, jpeg_quality: int) -> str:
    """An HxWx3 uint8 RGB image as a ``data:image/jpeg;base64,...`` URL, longest side <= max_side_px."""
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise ValueError(f"expected an HxWx3 uint8 image, got shape {array.shape} dtype {array.dtype}")
    picture = Image.fromarray(np.ascontiguousarray(array))
    if max_side_px is not None and max(picture.size) > max_side_px:
        picture.thumbnail((max_side_px, max_side_px), Image.Resampling.BICUBIC)
    buffer = io.BytesIO()
    picture.save(buffer, format="JPEG", quality=jpeg_quality)
    return "data:image/jpeg;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


# --------------------------------------------------------------------------------------------------
# The coach


@dataclass(frozen=True)
class VLMCoachConfig:
    """Every knob of the VLM coach. No secret lives here: the key comes from ``api_key_env``.

    Examples: OpenAI ``VLMCoachConfig()``; vLLM ``VLMCoachConfig(base_url="http://gpu:8000/v1",
    model="Qwen/Qwen2.5-VL-7B-Instruct")``; Ollama ``base_url="http://localhost:11434/v1"``;
    LM Studio ``base_url="http://localhost:1234/v1"``.
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o-mini"
    # the variable holding the key; None: OPENAI_API_KEY, sent to api.openai.com only (route_api_key)
    api_key_env: str | None = None
    mode: str = "two_step"  # one of MODES
    image_max_side_px: int | None = 224  # images are shrunk (aspect kept) to this longest side; None: as is
    jpeg_quality: int = 85  # 1..95
    detail: str = "low"  # OpenAI image detail, one of DETAILS ("low": 85 tokens per image)
    timeout_s: float = 10.0  # budget for one whole advise() call, all its requests together
    temperature: float | None = 0.0  # None: not sent (reasoning models accept only the default)
    max_output_tokens: int | None = 400  # sent as max_tokens; None: not sent
    use_json_schema: bool = True  # response_format json_schema, dropped if the server refuses it
    phase_prompt: str = "phase_v1"  # packaged template name or a .txt path
    impedance_prompt: str = "impedance_v1"
    combined_prompt: str = "combined_v1"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {sorted(MODES)}, got {self.mode!r}")
        if self.detail not in DETAILS:
            raise ValueError(f"detail must be one of {sorted(DETAILS)}, got {self.detail!r}")
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f"jpeg_quality must be in 1..95, got {self.jpeg_quality}")
        if self.image_max_side_px is not None and self.image_max_side_px < 16:
            raise ValueError(f"image_max_side_px must be >= 16 or None, got {self.image_max_side_px}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")


@dataclass(frozen=True)
class VLMCallInfo:
    """What one ``advise`` call cost and which prompts it used; for the runner's logs and results.

    ``usage`` has ``prompt_tokens``, ``completion_tokens``, ``total_tokens`` (summed over the call's
    requests, as the server reported them) and ``requests`` (HTTP requests sent).
    """

    model: str
    mode: str
    prompt_versions: tuple[str, ...]
    usage: dict[str, int]
    raw_replies: tuple[str, ...]
    latency_s: float
    json_schema: bool  # whether the last request carried response_format json_schema
    error: str | None = None
    clamped: bool = False  # the reply's K lay outside the impedance range and was clamped into it


@dataclass
class _CallRecord:
    prompt_versions: list[str] = field(default_factory=list)
    usage: dict[str, int] = field(
        default_factory=lambda: {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0, "requests": 0}
    )
    raw_replies: list[str] = field(default_factory=list)
    json_schema: bool = False
    clamped: bool = False

    def add_usage(self, usage: Any) -> None:
        for key in ("prompt_tokens", "completion_tokens", "total_tokens"):
            value = getattr(usage, key, None) if usage is not None else None
            if isinstance(value, int):
                self.usage[key] += value


def _is_openai_host(base_url: str) -> bool:
    return (urlparse(base_url).hostname or "").lower() in OPENAI_HOSTS


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` is this machine: ``localhost`` (and ``*.localhost``), 127.0.0.0/8, ``::1``."""
    host = host.strip("[]").lower()
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: it could resolve anywhere
        return False


@dataclass(frozen=True)
class ApiKeyRoute:
    """Which environment variable's key a coach sends to its base URL (``route_api_key``).

    ``env``: the variable to read; None: send no key (the placeholder). ``warning``: one line to log
    before the key is sent (plain HTTP to another machine), else None.
    """

    env: str | None
    warning: str | None = None


def route_api_key(base_url: str, api_key_env: str | None) -> ApiKeyRoute:
    """Decide where a key may go: only to the host it was meant for (see the module docstring).

    ``api_key_env`` None (or empty) means "not chosen": ``OPENAI_API_KEY``, and only for
    api.openai.com. A variable named explicitly is the user saying this server gets that key.
    """
    url = urlparse(base_url)
    host = (url.hostname or "").lower()
    if api_key_env:
        env = api_key_env
    elif host in OPENAI_HOSTS:
        env = DEFAULT_API_KEY_ENV
    else:
        return ApiKeyRoute(env=None)
    warning = None
    if url.scheme.lower() == "http" and not is_loopback_host(host):
        warning = (
            f"compliantvla: warning: sending the API key in {env} over plain HTTP to {host} (not this "
            "machine): anyone on the network path can read it; use https"
        )
    return ApiKeyRoute(env=env, warning=warning)


_WARNED: set[str] = set()  # warnings already logged in this process (one per host, not per episode)


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        logger.warning("%s", message)


def _says_json_schema_unsupported(err: Exception) -> bool:
    text = f"{err} {getattr(err, 'body', '')}".lower()
    return any(word in text for word in ("response_format", "json_schema", "structured output"))


class VLMCoach:
    """A Coach backed by a VLM over the OpenAI chat-completions API (see the module docstring).

    ``advise`` blocks for up to ``config.timeout_s`` and raises ``CoachReplyError`` on any failure;
    run it off the control loop (``coach.runner``).
    """

    needs_images: bool = True

    def __init__(self, config: VLMCoachConfig | None = None) -> None:
        try:
            import openai
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError("VLMCoach needs the openai package: pip install openai") from err
        self.config = config or VLMCoachConfig()
        self.name = f"vlm:{self.config.model}"
        self._openai = openai
        api_key = self._resolve_api_key()
        self._sends_key = api_key != LOCAL_API_KEY_PLACEHOLDER  # for the hint on a 401
        self._client = openai.OpenAI(
            base_url=self.config.base_url,
            api_key=api_key,
            timeout=self.config.timeout_s,
            max_retries=0,
        )
        if self.config.mode == "two_step":
            self._templates = {
                "phase": load_prompt(self.config.phase_prompt),
                "impedance": load_prompt(self.config.impedance_prompt),
            }
        else:
            self._templates = {"combined": load_prompt(self.config.combined_prompt)}
        self._json_schema_supported = self.config.use_json_schema
        self.last_call: VLMCallInfo | None = None

    def __repr__(self) -> str:
        return f"VLMCoach({self.config!r})"

    @property
    def prompt_versions(self) -> tuple[str, ...]:
        """Version tags of the prompts this coach sends, in request order."""
        return tuple(t.version for t in self._templates.values())

    @property
    def last_usage(self) -> dict[str, int]:
        """Token usage of the latest ``advise`` call (empty before the first)."""
        return dict(self.last_call.usage) if self.last_call else {}

    @property
    def last_prompt_versions(self) -> tuple[str, ...]:
        """Prompt versions the latest ``advise`` call sent (empty before the first)."""
        return self.last_call.prompt_versions if self.last_call else ()

    @property
    def json_schema_supported(self) -> bool:
        """False once the server refused ``response_format`` json_schema (or it was disabled)."""
        return self._json_schema_supported

    def advise(self, inp: CoachInput) -> Advice:
        """Ask the VLM; returns validated Advice or raises ``CoachReplyError`` (see the module docstring)."""
        return self.advise_with_info(inp)[0]

    def advise_with_info(self, inp: CoachInput) -> tuple[Advice, VLMCallInfo]:
        """Like ``advise``, also returning this call's ``VLMCallInfo`` (safe with concurrent callers)."""
        start_s = time.monotonic()
        deadline_s = start_s + self.config.timeout_s
        record = _CallRecord()
        error: str | None = None
        try:
            images = self._encode_images(inp)
            if self.config.mode == "combined":
                reply = parse_combined_reply(self._query("combined", inp, None, images, deadline_s, record))
                phase, impedance, reason = reply.phase, reply, reply.reason
            else:
                phase_reply = parse_phase_reply(self._query("phase", inp, None, images, deadline_s, record))
                phase = phase_reply.phase
                impedance = parse_impedance_reply(
                    self._query("impedance", inp, phase, images, deadline_s, record)
                )
                reason = " | ".join(r for r in (phase_reply.reason, impedance.reason) if r)
            stiffness_n_per_m, damping_ns_per_m = final_gains(impedance, inp.impedance_range)
            record.clamped = not np.array_equal(stiffness_n_per_m, np.asarray(impedance.stiffness_n_per_m))
        except CoachReplyError as err:
            error = str(err)
            err.call_info = self._finish(record, start_s, error)
            raise
        except Exception as err:
            error = f"{type(err).__name__}: {err}"
            self._finish(record, start_s, error)
            raise
        info = self._finish(record, start_s, None)
        advice = Advice(
            phase=phase,
            stiffness_n_per_m=stiffness_n_per_m,
            damping_ns_per_m=damping_ns_per_m,
            reason=reason,
            source=self.name,
            latency_s=info.latency_s,
            time_s=inp.time_s,
        )
        return advice, info

    # ----------------------------------------------------------------------------------------------

    def _resolve_api_key(self) -> str:
        route = route_api_key(self.config.base_url, self.config.api_key_env)
        key = os.environ.get(route.env) if route.env else None
        if key:
            if route.warning:
                _warn_once(route.warning)
            return key
        if _is_openai_host(self.config.base_url):
            raise ValueError(
                f"the environment variable {route.env or DEFAULT_API_KEY_ENV} holds no API key, "
                f"and {self.config.base_url} needs one"
            )
        return LOCAL_API_KEY_PLACEHOLDER

    def _finish(self, record: _CallRecord, start_s: float, error: str | None) -> VLMCallInfo:
        info = VLMCallInfo(
            model=self.config.model,
            mode=self.config.mode,
            prompt_versions=tuple(record.prompt_versions),
            usage=dict(record.usage),
            raw_replies=tuple(record.raw_replies),
            latency_s=time.monotonic() - start_s,
            json_schema=record.json_schema,
            error=error,
            clamped=record.clamped,
        )
        self.last_call = info
        return info

    def _encode_images(self, inp: CoachInput) -> list[tuple[str, str]]:
        missing = [key for key in IMAGE_KEYS if key not in inp.images]
        if missing:
            raise ValueError(f"{self.name} needs images {list(IMAGE_KEYS)}; missing {missing}")
        return [
            (
                key,
                encode_image_data_url(
                    inp.images[key],
                    max_side_px=self.config.image_max_side_px,
                    jpeg_quality=self.config.jpeg_quality,
                ),
            )
            for key in IMAGE_KEYS
        ]

    def _transport_error(self, kind: str, err: Exception) -> CoachReplyError:
        hint = ""
        if getattr(err, "status_code", None) == 401 and not self._sends_key:
            # keys go only where they were meant to (route_api_key): say how to send one
            hint = (
                " (no API key was sent to this server; name the variable holding its key with "
                "--coach-api-key-env, or api_key_env)"
            )
        return CoachReplyError(f"{self.name}: {kind} request failed ({type(err).__name__}): {err}{hint}")

    def _messages(self, prompt: str, images: list[tuple[str, str]]) -> list[dict[str, Any]]:
        content: list[dict[str, Any]] = [{"type": "text", "text": prompt}]
        for key, url in images:
            content.append({"type": "text", "text": _IMAGE_LABELS[key]})
            content.append({"type": "image_url", "image_url": {"url": url, "detail": self.config.detail}})
        return [{"role": "user", "content": content}]

    def _query(
        self,
        kind: str,
        inp: CoachInput,
        phase: Phase | None,
        images: list[tuple[str, str]],
        deadline_s: float,
        record: _CallRecord,
    ) -> str:
        """Send one request; return the reply's text. Raises CoachReplyError."""
        template: PromptTemplate = self._templates[kind]
        record.prompt_versions.append(template.version)
        request: dict[str, Any] = {
            "model": self.config.model,
            "messages": self._messages(template.render(inp, phase), images),
        }
        if self.config.temperature is not None:
            request["temperature"] = self.config.temperature
        if self.config.max_output_tokens is not None:
            request["max_tokens"] = self.config.max_output_tokens
        openai = self._openai
        while True:
            remaining_s = deadline_s - time.monotonic()
            if remaining_s <= 0:
                raise CoachReplyError(
                    f"{self.name}: time budget of {self.config.timeout_s} s spent before the {kind} request"
                )
            use_schema = self._json_schema_supported
            if use_schema:
                request["response_format"] = reply_json_schema(kind)
            else:
                request.pop("response_format", None)
            record.json_schema = use_schema
            record.usage["requests"] += 1
            try:
                completion = self._client.chat.completions.create(**request, timeout=remaining_s)
                break
            except (openai.BadRequestError, openai.UnprocessableEntityError) as err:
                if use_schema and _says_json_schema_unsupported(err):
                    logger.warning(
                        "%s: server refused response_format json_schema (%s); using tolerant JSON extraction",
                        self.name,
                        err.status_code,
                    )
                    self._json_schema_supported = False
                    continue
                raise self._transport_error(kind, err) from err
            except openai.OpenAIError as err:
                raise self._transport_error(kind, err) from err
        record.add_usage(getattr(completion, "usage", None))
        choices = getattr(completion, "choices", None)
        if not choices:
            raise CoachReplyError(f"{self.name}: {kind} reply has no choices")
        choice = choices[0]
        message = choice.message
        if getattr(message, "refusal", None):
            raise CoachReplyError(f"{self.name}: {kind} request refused: {message.refusal}")
        content = message.content
        if not isinstance(content, str) or not content.strip():
            message = f"{self.name}: {kind} reply is empty (finish_reason={choice.finish_reason})"
            raise CoachReplyError(message, raw_reply=content)
        record.raw_replies.append(content)
        if choice.finish_reason == "length":
            logger.warning("%s: %s reply truncated (finish_reason=length)", self.name, kind)
        return content
