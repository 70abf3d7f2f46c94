"""parse_plan reads numbered answers (with or without a Qwen3 think block) and rejects what the executor cannot run."""

import pytest

from planner.base import Planner, PlanError, ScriptedPlanner, parse_plan, strip_think
from planner.paper import paper_scenes
from planner.scene_io import canonical_text
from planner.symbolic import SymbolicPlanner


def test_numbered_lines_become_subtasks():
    text = "Here is the plan:\n1. Toggle grey box\n2) pick up grey key.\n3 - **toggle grey door**\n  4.  go to   goal\nDone."
    assert parse_plan(text) == ("toggle grey box", "pick up grey key", "toggle grey door", "go to goal")


def test_think_block_is_removed_without_dropping_characters():
    assert parse_plan("<think>\n1. go to red ball\nhmm\n</think>\n\n1. go to goal") == ("go to goal",)
    # no think block: nothing is dropped (the original lost the first 9 characters here)
    assert parse_plan("1. go to goal") == ("go to goal",)
    assert strip_think("1. go to goal") == "1. go to goal"
    assert parse_plan("<think></think>1. go to goal") == ("go to goal",)


def test_unclosed_think_block_is_an_error():
    with pytest.raises(PlanError, match="never closes"):
        parse_plan("<think>\nlet me see, 1. go to goal")


@pytest.mark.parametrize(
    "text, phrase",
    [
        ("", "no numbered steps"),
        ("Go to the goal.", "no numbered steps"),
        ("1. open the red door\n2. go to goal", "step 1 'open the red door'"),
        ("1. go to goal\n2. drop red key", "step 2"),
        ("1. pick up pink key", "pink"),
    ],
)
def test_out_of_vocabulary_answers_are_rejected(text, phrase):
    with pytest.raises(PlanError, match=phrase):
        parse_plan(text)


def test_scripted_planner_answers_from_its_script():
    paper = paper_scenes()[-1]
    fixed = ScriptedPlanner("1. go to goal")
    assert isinstance(fixed, Planner)
    result = fixed.plan(paper.text)
    assert result.steps == ("go to goal",) and result.path == "scripted" and result.ok
    mapped = ScriptedPlanner({canonical_text(paper.text): "\n".join(f"{i}. {s}" for i, s in enumerate(paper.expected, 1))})
    assert mapped.plan(paper.text.lower()).steps == paper.expected
    missing = mapped.plan(paper_scenes()[0].text)
    assert not missing.ok and "not in the script" in missing.error
    broken = ScriptedPlanner("1. fly").plan(paper.text)
    assert not broken.ok and broken.failures == ("parse_error",) and "fly" in broken.error


def test_symbolic_planner_is_a_planner():
    assert isinstance(SymbolicPlanner(), Planner)
