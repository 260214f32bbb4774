"""Build a coach from plain configuration (strings and numbers), e.g. inside a worker process.

``CoachSpec`` is what ``--coach`` and its flags become; it holds no client and no secret (the API
key stays in the environment variable named by ``api_key_env``), so it pickles to pool workers and
is safe to write into results. ``build_coach(spec, task, seed)`` makes the coach there.

Which key goes where is ``coach.vlm.route_api_key``'s decision: with ``api_key_env`` None (no
``--coach-api-key-env``) ``OPENAI_API_KEY`` goes to api.openai.com only; another ``base_url`` gets a
key only when its variable is named explicitly.

Kinds (``COACH_KINDS``):

==============  ===============================================================================
``offline``     the default offline coach (``DEFAULT_OFFLINE``: ``scenario``)
``rules``       the rule coach v1 (``coach.rules.RuleCoach``)
``scenario``    the offline coach v2 with the scenario library (``coach.scenario.ScenarioCoach``)
``openai``      a VLM over any OpenAI-compatible API (``coach.vlm.VLMCoach``): ``base_url``,
                ``model``, ``api_key_env``, ``mode``, ``timeout_s``
``replay``      the advice recorded in an earlier episode (``coach.replay.ReplayCoach``):
                ``replay_path`` (episode.json or results.json; task and seed pick the episode)
==============  ===============================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from compliantvla.coach.base import Coach
from compliantvla.formats import COACH_MODES, check_choice

COACH_KINDS: tuple[str, ...] = ("offline", "rules", "scenario", "openai", "replay")
# What ``offline`` means. v2, since on R1 and R2 (5 seeds each, severity 1) it gives the same advice,
# outcomes and peak forces as v1 (README, "The offline coach: v1 and v2"), and it adapts to other
# instructions through its scenario library.
DEFAULT_OFFLINE = "scenario"
# CoachSpec fields handed to VLMCoachConfig as they are (same names, same defaults)
VLM_PASSTHROUGH: tuple[str, ...] = (
    "image_max_side_px",
    "jpeg_quality",
    "detail",
    "temperature",
    "max_output_tokens",
    "use_json_schema",
    "phase_prompt",
    "impedance_prompt",
    "combined_prompt",
)


@dataclass(frozen=True)
class CoachSpec:
    """Everything needed to build a coach, as plain values (see the module docstring)."""

    kind: str = "offline"
    base_url: str | None = None  # openai: None means api.openai.com
    model: str | None = None  # openai: None means gpt-4o-mini
    # openai: the variable holding the key (the key is never stored); None: OPENAI_API_KEY, and only
    # for api.openai.com (an explicit variable is sent to base_url, whatever host it names)
    api_key_env: str | None = None
    mode: str = "two_step"  # openai: "two_step" (the paper) or "combined" (formats.COACH_MODES)
    timeout_s: float | None = None  # openai: budget of one advise() call; None: VLMCoachConfig's
    replay_path: str | None = None  # replay: the recording
    # openai: the rest of VLMCoachConfig's knobs, with its defaults (a test keeps them equal)
    image_max_side_px: int | None = 224  # images shrunk to this longest side [px]; None: as is
    jpeg_quality: int = 85  # 1..95
    detail: str = "low"  # OpenAI image detail: "low" (85 tokens per image), "high" or "auto"
    temperature: float | None = 0.0  # None: not sent (reasoning models accept only the default)
    max_output_tokens: int | None = 400  # sent as max_tokens; None: not sent
    use_json_schema: bool = True  # response_format json_schema, dropped if the server refuses it
    phase_prompt: str = "phase_v1"  # packaged template name or a .txt path
    impedance_prompt: str = "impedance_v1"
    combined_prompt: str = "combined_v1"

    def __post_init__(self) -> None:
        if self.kind not in COACH_KINDS:
            raise ValueError(f"unknown coach {self.kind!r}; expected one of {', '.join(COACH_KINDS)}")
        check_choice("coach mode", self.mode, COACH_MODES)
        if self.kind == "replay" and not self.replay_path:
            raise ValueError("--coach replay needs --coach-replay PATH (an episode.json or results.json)")

    @property
    def needs_images(self) -> bool:
        """Whether the coach looks at camera images (the env must then be able to render)."""
        return self.kind == "openai"

    def describe(self) -> dict[str, Any]:
        """What results files record about the coach (never a key)."""
        out: dict[str, Any] = {"kind": self.kind}
        if self.kind == "offline":
            out["offline"] = DEFAULT_OFFLINE
        if self.kind == "openai":
            from compliantvla.coach.vlm import route_api_key

            base_url = self.base_url or "https://api.openai.com/v1"
            out.update(
                base_url=base_url,
                model=self.model or "gpt-4o-mini",
                api_key_env=route_api_key(base_url, self.api_key_env).env,  # the one really read
                mode=self.mode,
                timeout_s=self.timeout_s,
                **{name: getattr(self, name) for name in VLM_PASSTHROUGH},
            )
        if self.kind == "replay":
            out["replay_path"] = self.replay_path
        return out


def build_coach(spec: CoachSpec | str, task: str | None = None, seed: int | None = None) -> Coach:
    """A fresh coach for one episode (``task``/``seed`` select the recording for ``replay``)."""
    if isinstance(spec, str):
        spec = CoachSpec(kind=spec)
    kind = DEFAULT_OFFLINE if spec.kind == "offline" else spec.kind
    if kind == "rules":
        from compliantvla.coach.rules import RuleCoach

        return RuleCoach()
    if kind == "scenario":
        from compliantvla.coach.scenario import ScenarioCoach

        return ScenarioCoach()
    if kind == "openai":
        from compliantvla.coach.vlm import VLMCoach, VLMCoachConfig

        options: dict[str, Any] = {"api_key_env": spec.api_key_env, "mode": spec.mode}
        if spec.base_url:
            options["base_url"] = spec.base_url
        if spec.model:
            options["model"] = spec.model
        if spec.timeout_s is not None:
            options["timeout_s"] = spec.timeout_s
        options.update({name: getattr(spec, name) for name in VLM_PASSTHROUGH})
        return VLMCoach(VLMCoachConfig(**options))
    if kind == "replay":
        from compliantvla.coach.replay import ReplayCoach

        assert spec.replay_path is not None
        return ReplayCoach.from_file(spec.replay_path, task, seed)
    raise ValueError(f"unknown coach {spec.kind!r}")
