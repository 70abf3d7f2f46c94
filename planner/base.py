"""What every planner backend returns, and how raw model text becomes a plan.

`Planner` is the one interface the episode loop and the benchmark use: scene text in,
`PlanResult` out, never an exception for a bad plan (the error is in the result).
`parse_plan` is the original's parser (numbered lines after a Qwen3 think block,
SPEC Part B 6.2) without its bugs: it never drops characters when no think block is
present, and it rejects steps outside the executor's vocabulary instead of passing them on.
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from jaxgrid.missions import MISSION_TO_ID

from planner.scene_io import canonical_text

# Which route produced a plan (recorded for every plan; counted by the benchmark).
PATHS = ("llm_first_try", "repaired", "fallback", "symbolic", "scripted", "failed")

_STEP_RE = re.compile(r"^(?:step\s*)?(\d+)\s*[.):\-]?\s+(.*)$")
_MARKUP = str.maketrans("", "", "*`_\"'")


class PlanError(ValueError):
    """Raw text that holds no usable plan; the message says which line and why."""


class BackendError(RuntimeError):
    """A model backend could not answer (server unreachable, prompt too long): reported, never fatal."""


@dataclass(frozen=True)
class PlanResult:
    """A plan (or its absence) with how it was made.

    steps: subtasks from `jaxgrid.MISSIONS`, or None when no plan could be produced.
    path: one of `PATHS`. attempts: LLM generations used. failures: the verifier's
    reason (or "parse_error", "not_shortest", "backend_error") for each rejected
    attempt, in order. llm_decisions: how many times the model actually chose between
    allowed tokens (None when the decoder cannot tell; 0 means the grammar forced the plan).
    """

    steps: tuple[str, ...] | None
    raw_text: str
    path: str
    latency_s: float
    attempts: int = 0
    tokens_generated: int = 0
    failures: tuple[str, ...] = ()
    error: str | None = None
    cached: bool = False
    llm_decisions: int | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def ok(self) -> bool:
        return self.steps is not None


@runtime_checkable
class Planner(Protocol):
    """Scene text (SPEC Part B 2, any case) -> PlanResult."""

    name: str

    def plan(self, scene_text: str) -> PlanResult: ...


def strip_think(text: str) -> str:
    """The answer after a `<think>...</think>` block (Qwen3), or the text unchanged if there is none.

    Raises PlanError for a think block that never closes: the model ran out of tokens
    while thinking and gave no answer.
    """
    close = text.rfind("</think>")
    if close >= 0:
        return text[close + len("</think>") :]
    if "<think>" in text:
        raise PlanError("the model's <think> block never closes: no answer after it")
    return text


def normalise_step(text: str) -> str:
    """Lower-case, drop markdown and trailing punctuation, collapse spaces."""
    return " ".join(text.translate(_MARKUP).lower().strip().rstrip(".;,").split())


def parse_plan(text: str) -> tuple[str, ...]:
    """Subtasks of the numbered lines of `text` (other lines are ignored).

    Raises PlanError naming the first numbered line that is not a vocabulary subtask,
    or when there is no numbered line at all.
    """
    steps = []
    for line in strip_think(text).splitlines():
        match = _STEP_RE.match(line.strip().translate(_MARKUP).strip())
        if not match:
            continue
        step = normalise_step(match.group(2))
        if step not in MISSION_TO_ID:
            raise PlanError(f"step {match.group(1)} {step!r} is not a subtask the executor knows")
        steps.append(step)
    if not steps:
        raise PlanError("no numbered steps in the answer")
    return tuple(steps)


def format_plan(steps) -> str:
    """The plan as the numbered lines a model is asked to write."""
    return "\n".join(f"{i}. {step}" for i, step in enumerate(steps, 1))


@dataclass(frozen=True)
class ScriptedPlanner:
    """A planner that answers from a script, for tests of the loops around planners.

    script: raw answer text for every scene, or a mapping from canonical scene text to
    raw answer text (scenes not in it get no plan).
    """

    script: str | Mapping[str, str]
    name: str = "scripted"

    def plan(self, scene_text: str) -> PlanResult:
        start = time.perf_counter()
        if isinstance(self.script, str):
            raw = self.script
        else:
            raw = self.script.get(canonical_text(scene_text))
            if raw is None:
                return PlanResult(None, "", "scripted", time.perf_counter() - start, error="scene not in the script")
        try:
            steps = parse_plan(raw)
        except PlanError as err:
            return PlanResult(None, raw, "scripted", time.perf_counter() - start, failures=("parse_error",), error=str(err))
        return PlanResult(steps, raw, "scripted", time.perf_counter() - start)
