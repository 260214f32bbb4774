"""The offline coach v2: RuleCoach's phases, impedance from the scenario library.

``ScenarioCoach`` is a ``RuleCoach`` (same phase logic, same memory, same task-context handling)
whose numbers come from the scenario that best matches the instruction (``coach.library``):

Phase: ``RuleCoach.phase`` (wrench and its peak since the last query, EE velocity against the
commanded motion, gripper state, contact memory) with the scenario's contact threshold
(``force_expectation_n.contact_threshold``) as ``contact_n``. (A wrench-rate rule, "a light force
rising by > 1 N between two queries is contact", was tried and dropped: start-up inertial
transients of 1.1-1.6 N made it call contact at t = 0.5 s in 8 of 10 R1/R2 episodes, and the peak
forces rose.)

Stiffness: ``RuleCoach.stiffness`` itself (the paper's hierarchy, the motion-axis rule with its
hysteresis, the contact normal at the minimum and the tangential axes at the Approaching level in
Contact, the transmit rule), run with the scenario's numbers instead of the fixed ones:

- the range is the scenario's overall range, from Contact's low (the contact normal) to the highest
  phase high, clipped into the task's ``CoachInput.impedance_range`` (the task context wins);
- each phase's level (``RuleCoach.phase_fraction``) is the middle of the scenario's range for that
  phase, as a fraction of that range;
- the motion-axis role is ``CoachInput.extra["motion_axis_role"]`` when the task gives one, else the
  scenario's ``primary_axis_role``;
- in Contact with role ``"free"``, every axis whose |F| exceeds the scenario's
  ``force_expectation_n.max`` also goes to the minimum. (Not for ``"transmit"``: there RuleCoach
  keeps the other axes at their level on purpose, a soft vertical axis lets a pusher ride up the
  face it pushes; on R1 this rule softened z in 3 of 5 episodes.)

The entries for R1 and R2 hold the values RuleCoach was tuned to there, so v2 equals v1 on them up
to the phase rules above; elsewhere the scenario's numbers differ from v1's one-size range.

D = ``damping_ratio`` (15 %) of K. The reason names the scenario, the retrieval backend and its
score, e.g. ``"... | scenario wipe_surface (embed 0.93)"``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from compliantvla.coach.base import Advice, CoachInput, Phase
from compliantvla.coach.library import Match, ScenarioLibrary, ScenarioRetriever
from compliantvla.coach.rules import RuleCoach
from compliantvla.formats import MOTION_AXIS_ROLES, ImpedanceRange


@dataclass
class ScenarioCoach(RuleCoach):
    """Offline coach v2 (``--coach scenario``; see the module docstring). No network, no GPU."""

    library: ScenarioLibrary | None = None  # None: the packaged library
    retrieval: str = "auto"  # "auto" | "embed" | "tfidf" (see coach.library)
    name: str = "offline-scenario-v2"
    _retriever: ScenarioRetriever | None = None
    _match: Match | None = None
    _match_instruction: str | None = None

    def reset(self) -> None:
        """Forget the episode's memory; prepare the retriever (loads the embedding model once)."""
        super().reset()
        self.retriever.prepare()

    def prepare(self, inp: CoachInput) -> None:
        """Retrieve the scenario for this episode's instruction now (called by the runner's reset)."""
        self.scenario_match(inp.instruction)

    @property
    def retriever(self) -> ScenarioRetriever:
        if self._retriever is None:
            self._retriever = ScenarioRetriever(self.library, self.retrieval)
        return self._retriever

    def scenario_match(self, instruction: str) -> Match:
        """The scenario for ``instruction`` (cached; retrieval runs once per instruction)."""
        if self._match is None or instruction != self._match_instruction:
            self._match = self.retriever.match(instruction)
            self._match_instruction = instruction
        return self._match

    def phase(self, inp: CoachInput) -> tuple[Phase, str]:
        """RuleCoach's phase, with the matched scenario's contact threshold."""
        self.contact_n = self.scenario_match(inp.instruction).scenario.force.contact_threshold_n
        return super().phase(inp)

    def effective_range(self, inp: CoachInput) -> ImpedanceRange:
        """The scenario's overall range (Contact's low .. the highest high), inside the task's range."""
        ranges = self.scenario_match(inp.instruction).scenario.k_range_n_per_m
        task = inp.impedance_range
        lo = min(r[0] for r in ranges.values())
        hi = max(r[1] for r in ranges.values())
        lo = float(np.clip(lo, task.min_n_per_m, task.max_n_per_m))
        hi = float(np.clip(hi, lo, task.max_n_per_m))
        return ImpedanceRange(lo, hi)

    def phase_fractions(self, inp: CoachInput) -> dict[Phase, float]:
        """Each phase's level (the middle of its scenario range) as a fraction of ``effective_range``."""
        ranges = self.scenario_match(inp.instruction).scenario.k_range_n_per_m
        eff = self.effective_range(inp)
        span = eff.max_n_per_m - eff.min_n_per_m
        out = {}
        for phase, (lo, hi) in ranges.items():
            mid = 0.5 * (lo + hi)
            out[phase] = float(np.clip((mid - eff.min_n_per_m) / span, 0.0, 1.0)) if span > 0 else 1.0
        return out

    def stiffness(self, phase: Phase, inp: CoachInput) -> np.ndarray:
        m = self.scenario_match(inp.instruction)
        extra = dict(inp.extra)
        if extra.get("motion_axis_role") not in MOTION_AXIS_ROLES:
            extra["motion_axis_role"] = m.scenario.primary_axis_role
        scoped = dataclasses.replace(inp, impedance_range=self.effective_range(inp), extra=extra)
        self.phase_fraction = self.phase_fractions(inp)
        k = super().stiffness(phase, scoped)
        if phase is Phase.CONTACT and extra["motion_axis_role"] == "free":
            # forces beyond what the scenario expects: that axis goes to the lowest stiffness too
            f = np.abs(self.force_evidence(inp))
            k[f > m.scenario.force.max_n] = scoped.impedance_range.min_n_per_m
        return inp.impedance_range.clip(k)

    def advise(self, inp: CoachInput) -> Advice:
        advice = super().advise(inp)
        m = self.scenario_match(inp.instruction)
        tag = "default " if m.is_default else ""
        advice.reason = f"{advice.reason} | scenario {tag}{m.scenario.id} ({m.method} {m.score:.2f})"
        return advice
