"""The decoding modes over a fake backend: paths, back-prompts with the verifier's reason, fallback, failures."""

import pytest

from planner.base import BackendError
from planner.decoding import DecodeConfig, Generation, decode, grammar_for
from planner.grammar import to_gbnf
from planner.paper import paper_scenes

PAPER = {p.id: p for p in paper_scenes()}
TEXT = PAPER["multi_2"].text


class Backend:
    """Answers from a list, recording every (messages, grammar) it was asked with."""

    def __init__(self, *answers):
        self.answers = list(answers)
        self.calls = []

    def __call__(self, messages, language):
        self.calls.append((messages, language))
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return Generation(answer, tokens=len(answer.split()))


GOOD = "1. pick up yellow key\n2. toggle yellow door\n3. go to goal"
BAD = "1. toggle yellow door\n2. go to goal"


def test_first_try():
    backend = Backend(GOOD)
    result = decode(backend, TEXT, DecodeConfig(mode="verified"))
    assert result.path == "llm_first_try" and result.steps == PAPER["multi_2"].expected and result.attempts == 1
    messages, grammar = backend.calls[0]
    assert messages[0]["role"] == "system" and messages[-1]["content"] == TEXT.lower()
    assert to_gbnf(grammar) == grammar_for(TEXT, DecodeConfig(mode="verified"))


def test_repair_sends_the_verifier_reason_back():
    backend = Backend(BAD, GOOD)
    result = decode(backend, TEXT, DecodeConfig(mode="verified", repairs=2))
    assert result.path == "repaired" and result.attempts == 2 and result.failures == ("locked_without_key",)
    second = backend.calls[1][0]
    assert second[-2] == {"role": "assistant", "content": BAD}
    assert "step 1 (toggle yellow door)" in second[-1]["content"] and "key" in second[-1]["content"]
    assert result.tokens_generated == len(BAD.split()) + len(GOOD.split())


def test_fallback_after_all_repairs_fail():
    backend = Backend(BAD, "1. go to goal", "no plan here")
    result = decode(backend, TEXT, DecodeConfig(mode="verified", repairs=2))
    assert result.path == "fallback" and result.steps == PAPER["multi_2"].expected
    assert result.failures == ("locked_without_key", "unreachable", "parse_error") and result.attempts == 3


def test_failure_without_fallback():
    result = decode(Backend(BAD), TEXT, DecodeConfig(mode="verified", repairs=0, fallback=False))
    assert result.path == "failed" and result.steps is None and "no valid plan" in result.error


def test_grammar_and_free_modes_do_not_verify():
    result = decode(Backend(BAD), TEXT, DecodeConfig(mode="grammar"))
    assert result.path == "llm_first_try" and result.steps == ("toggle yellow door", "go to goal")
    backend = Backend("<think>hmm</think>\n1. go to goal")
    result = decode(backend, TEXT, DecodeConfig(mode="free"))
    assert result.steps == ("go to goal",) and backend.calls[0][1] is None
    unparsable = decode(Backend("I would go to the goal."), TEXT, DecodeConfig(mode="free"))
    assert not unparsable.ok and unparsable.failures == ("parse_error",) and "no numbered steps" in unparsable.error


def test_backend_errors_are_reported_not_raised():
    down = BackendError("server unreachable")
    result = decode(Backend(down), TEXT, DecodeConfig(mode="grammar"))
    assert result.path == "failed" and result.error == "server unreachable"
    result = decode(Backend(down), TEXT, DecodeConfig(mode="verified"))
    assert result.path == "fallback" and result.ok and result.failures == ("backend_error",)


def test_a_longer_valid_plan_is_sent_back_with_a_length_bound():
    longer = "1. toggle grey box\n2. pick up grey key\n3. toggle grey door\n4. go to goal"
    backend = Backend(longer, GOOD)
    result = decode(backend, TEXT, DecodeConfig(mode="verified"))
    assert result.path == "repaired" and result.steps == PAPER["multi_2"].expected and result.failures == ("not_shortest",)
    assert "has 4 steps; a plan with 3 steps exists" in backend.calls[1][0][-1]["content"]
    first, second = backend.calls[0][1], backend.calls[1][1]
    assert max(len(p) for p in first.plans()) > 3 and max(len(p) for p in second.plans()) == 3
    lenient = decode(Backend(longer), TEXT, DecodeConfig(mode="verified", shortest=False))
    assert lenient.path == "llm_first_try" and len(lenient.steps) == 4


@pytest.mark.parametrize("kw", [{"mode": "beam"}, {"grammar_steps": "all"}, {"repairs": -1}, {"mode": "grammar", "grammar_steps": "none"}])
def test_bad_configs_are_rejected(kw):
    with pytest.raises(ValueError):
        DecodeConfig(**kw)
