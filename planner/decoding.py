"""The decoding modes, written once for every LLM backend.

A backend supplies `generate(messages, language) -> Generation`, where `language` is
the scene's `PlanLanguage` (what a grammar allows; None = unconstrained); this module
turns it into a plan: `free` parses the raw answer, `grammar` constrains it, `verified`
adds the verifier with back-prompting (the verifier's reason is sent back as the next
user turn, up to `repairs` times) and then the symbolic plan or a failure. With
`shortest`, verified mode also rejects a valid plan that is longer than the symbolic
planner's, and its repair is constrained to plans of that length. Every result records
the path that produced it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from planner.base import BackendError, PlanError, PlanResult, parse_plan
from planner.grammar import PlanLanguage, plan_language, to_gbnf
from planner.prompt import plan_messages, repair_message, shorter_message
from planner.scene_io import parse_scene
from planner.symbolic import shortest_plan
from planner.verify import verify

MODES = ("free", "grammar", "verified")
GRAMMAR_STEPS = ("none", "present", "useful", "valid")


@dataclass(frozen=True)
class Generation:
    """One model answer: its text, how many tokens it holds, and (when known) how many times the model chose."""

    text: str
    tokens: int
    decisions: int | None = None


@dataclass(frozen=True)
class DecodeConfig:
    """How a backend is asked for plans (part of the plan-cache key).

    grammar_steps: which steps a non-final line may hold ("present", "useful" or
    "valid", see `planner.grammar.plan_grammar`); "none" decodes without a grammar
    (verified mode on a backend without GBNF). The default, "present", only spells (any
    step naming an object in the scene): the model plans, the verifier checks, as in the
    main job; "valid" encodes the world's rules in the grammar. repairs: back-prompts after an invalid
    plan in verified mode. fallback: use the symbolic plan when no repair succeeds
    (otherwise the result is a failure). shortest: verified mode also demands the
    shortest plan's length (the symbolic planner is the judge).
    """

    mode: str = "verified"
    grammar_steps: str = "present"
    max_steps: int = 10
    repairs: int = 2
    fallback: bool = True
    shortest: bool = True

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.grammar_steps not in GRAMMAR_STEPS:
            raise ValueError(f"grammar_steps must be one of {GRAMMAR_STEPS}, got {self.grammar_steps!r}")
        if self.mode == "grammar" and self.grammar_steps == "none":
            raise ValueError("grammar mode needs grammar_steps other than 'none'")
        if self.repairs < 0:
            raise ValueError(f"repairs must be >= 0, got {self.repairs}")


Generate = Callable[[list, "PlanLanguage | None"], Generation]


def language_for(scene_text: str, config: DecodeConfig, max_steps: int | None = None) -> PlanLanguage | None:
    """The constraint the mode puts on this scene's answers (None when unconstrained)."""
    if config.mode == "free" or config.grammar_steps == "none":
        return None
    return plan_language(parse_scene(scene_text), max_steps=max_steps or config.max_steps, steps=config.grammar_steps)


def grammar_for(scene_text: str, config: DecodeConfig) -> str | None:
    """GBNF text of the first attempt's constraint (None when unconstrained): part of the cache key."""
    language = language_for(scene_text, config)
    return None if language is None else to_gbnf(language)


def decode(generate: Generate, scene_text: str, config: DecodeConfig, prompt: Callable[[str], list] = plan_messages) -> PlanResult:
    """A plan for `scene_text` from `generate` under `config` (never raises for a bad answer). `prompt` builds
    the first chat (the few-shot prompt; a fine-tuned model's `planner.prompt.compact_messages`)."""
    start = time.perf_counter()
    scene = parse_scene(scene_text)
    language = language_for(scene_text, config)
    best = shortest_plan(scene) if config.mode == "verified" and config.shortest else None
    messages = prompt(scene_text)
    failures, tokens, raw, backend_error, decisions = [], 0, "", None, 0
    attempts = 1 + (config.repairs if config.mode == "verified" else 0)
    for attempt in range(attempts):
        try:
            generation = generate(messages, language)
        except BackendError as err:
            failures.append("backend_error")
            if config.mode != "verified":
                return _result(None, raw, "failed", start, attempt + 1, tokens, failures, str(err))
            attempts, backend_error = attempt + 1, str(err)
            break
        tokens += generation.tokens
        decisions = None if decisions is None or generation.decisions is None else decisions + generation.decisions
        raw = generation.text
        try:
            steps = parse_plan(raw)
        except PlanError as err:
            failures.append("parse_error")
            if config.mode != "verified":
                return _result(None, raw, "llm_first_try", start, attempt + 1, tokens, failures, str(err), decisions)
            messages = messages + [
                {"role": "assistant", "content": raw},
                {"role": "user", "content": f"That answer has no usable plan: {err}. Write a numbered plan."},
            ]
            continue
        if config.mode != "verified":
            return _result(steps, raw, "llm_first_try", start, 1, tokens, failures, None, decisions)
        check = verify(steps, scene)
        if check.ok and (best is None or len(steps) <= len(best)):
            path = "llm_first_try" if attempt == 0 else "repaired"
            return _result(steps, raw, path, start, attempt + 1, tokens, failures, None, decisions)
        if check.ok:  # valid but longer than it needs to be: ask again, and allow no more lines than needed
            failures.append("not_shortest")
            messages = messages + [{"role": "assistant", "content": raw}, shorter_message(len(steps), len(best))]
            language = language_for(scene_text, config, max_steps=len(best)) if language is not None else None
            continue
        failures.append(check.reason.value)
        messages = messages + [{"role": "assistant", "content": raw}, repair_message(check)]
    if config.fallback:
        steps = shortest_plan(scene)
        if steps is not None:
            return _result(steps, raw, "fallback", start, attempts, tokens, failures, backend_error, decisions)
        error = "no valid plan: the mission is unreachable"
        return _result(None, raw, "failed", start, attempts, tokens, failures, error, decisions)
    error = backend_error or f"no valid plan after {attempts} attempts"
    return _result(None, raw, "failed", start, attempts, tokens, failures, error, decisions)


def _result(steps, raw, path, start, attempts, tokens, failures, error=None, decisions=None) -> PlanResult:
    return PlanResult(
        steps=steps,
        raw_text=raw,
        path=path,
        latency_s=time.perf_counter() - start,
        attempts=attempts,
        tokens_generated=tokens,
        failures=tuple(failures),
        error=error,
        llm_decisions=decisions,
    )
