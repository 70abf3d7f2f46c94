"""verify() accepts valid plans and rejects each kind of bad plan at the right step, with the right reason."""

import pytest
from hypothesis import given, settings

from jaxgrid.scene import Door, Scene
from planner.paper import paper_scenes
from planner.symbolic import shortest_plan
from planner.verify import Reason, VerifyResult, verify
from planner_strategies import scenes

PAPER = {p.id: p for p in paper_scenes()}


def scene(scene_id):
    return PAPER[scene_id].text.lower()  # as the live loop sends it


BAD = [
    ("multi_2", [], None, Reason.EMPTY_PLAN),
    ("multi_0", ["open the green door", "go to goal"], 1, Reason.UNKNOWN_SUBTASK),
    ("multi_0", ["go to blue ball", "go to goal"], 1, Reason.NO_SUCH_OBJECT),
    ("multi_0", ["pick up grey key", "go to goal"], 1, Reason.NO_SUCH_OBJECT),  # no grey box could hide it
    ("multi_4", ["pick up red key", "toggle red door", "go to goal"], 1, Reason.NOT_REVEALED),
    ("multi_4", ["toggle red box", "toggle red box", "go to goal"], 2, Reason.OBJECT_GONE),
    ("multi_2", ["pick up yellow key", "toggle yellow door", "pick up yellow key", "go to goal"], 3, Reason.OBJECT_GONE),
    ("multi_2", ["pick up yellow key", "go to yellow key", "go to goal"], 2, Reason.OBJECT_CARRIED),
    ("multi_4", ["go to purple key", "go to goal"], 1, Reason.UNREACHABLE),
    ("multi_4", ["go to goal"], 1, Reason.UNREACHABLE),
    ("multi_2", ["pick up yellow ball", "pick up yellow key", "toggle yellow door", "go to goal"], 2, Reason.HANDS_FULL),
    ("multi_2", ["toggle yellow door", "go to goal"], 1, Reason.LOCKED_WITHOUT_KEY),
    ("multi_2", ["pick up yellow key", "toggle grey door", "go to goal"], 2, Reason.LOCKED_WITHOUT_KEY),  # wrong key
    ("multi_0", ["go to goal", "go to red key"], 2, Reason.STEP_AFTER_GOAL),
    ("multi_2", ["pick up yellow key", "toggle yellow door"], 2, Reason.MISSION_NOT_ACHIEVED),
    ("gto_0", ["go to green key", "go to grey ball"], 2, Reason.MISSION_NOT_ACHIEVED),
]


@pytest.mark.parametrize("scene_id, plan, step, reason", BAD)
def test_bad_plans_fail_with_the_right_reason(scene_id, plan, step, reason):
    result = verify(plan, scene(scene_id))
    assert result == VerifyResult(False, step, reason, plan[step - 1] if step else None)
    assert result.message() and (step is None or f"step {step}" in result.message())


def test_the_key_is_used_up_when_it_unlocks():
    """After unlocking, the hands are free (the next key can be picked) and the key is gone."""
    multi_6 = scene("multi_6")
    assert verify(PAPER["multi_6"].expected, multi_6).ok
    used = ["toggle yellow box", "pick up yellow key", "toggle yellow door", "toggle yellow door", "go to yellow key"]
    assert verify(used + ["go to goal"], multi_6) == VerifyResult(False, 5, Reason.OBJECT_GONE, "go to yellow key")


def test_the_box_must_be_opened_before_its_key_and_is_then_gone():
    multi_4 = scene("multi_4")
    assert verify(["toggle red box", "pick up red key", "toggle red door", "go to goal"], multi_4).ok
    assert verify(["toggle red box", "go to red box", "go to goal"], multi_4).reason == Reason.OBJECT_GONE


def test_known_contents_empty_box_holds_no_key():
    two = Scene(
        ("left", "right"),
        (Door(("left", "right"), "red", True),),
        {"left": ("red box",), "right": ("goal",)},
        "left",
        "go to goal",
        box_contents={},
    )
    assumed = ["toggle red box", "pick up red key", "toggle red door", "go to goal"]
    assert verify(assumed, two).ok
    truth = Scene(two.rooms, two.doors, two.objects, two.agent_room, two.mission, box_contents={"blue": "key"})
    assert verify(assumed, truth) == VerifyResult(False, 2, Reason.NO_SUCH_OBJECT, "pick up red key")


def test_detours_are_valid_but_longer():
    plan = ["go to yellow ball", "pick up yellow key", "toggle yellow door", "go to red door", "toggle red door", "go to goal"]
    assert verify(plan, scene("multi_2")).ok
    assert len(plan) > len(PAPER["multi_2"].expected)


def test_all_expected_paper_plans_are_valid():
    for paper in paper_scenes():
        for plan in (paper.expected,) + paper.also_accepted:
            assert verify(plan, paper.text).ok, paper.id


@settings(max_examples=200, deadline=None)
@given(scenes())
def test_any_proper_prefix_of_a_shortest_plan_is_rejected(scene):
    plan = shortest_plan(scene)
    if plan is None:
        return
    assert verify(plan, scene).ok
    for cut in range(len(plan) - 1, 0, -1):
        result = verify(plan[:cut], scene)
        if plan[cut - 1] != scene.mission:
            assert not result.ok
