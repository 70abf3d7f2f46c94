"""The symbolic planner returns the exact shortest plan, deterministically, on every scene shape."""

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrid.missions import MISSIONS
from jaxgrid.scene import Door, Scene, scene_text
from planner.abstract import Reason, apply, initial_state, world_of
from planner.paper import paper_scenes
from planner.scene_io import parse_scene
from planner.symbolic import SymbolicPlanner, candidate_steps, shortest_plan
from planner.verify import verify
from planner_strategies import scenes

ONE = ("only",)
TWO = ("left", "right")
THREE = ("upper left", "lower left", "right")
FOUR = ("upper left", "lower left", "upper right", "lower right")


def two_rooms(locked, left, right, mission="go to goal", **kw):
    return Scene(TWO, (Door(TWO, "red", locked),), {"left": left, "right": right}, "left", mission, **kw)


CASES = {
    "one room, go to goal": (
        Scene(ONE, (), {"only": ("red ball", "blue door", "goal")}, "only", "go to goal"),
        ("go to goal",),
    ),
    "one room, pick up a listed key": (
        Scene(ONE, (), {"only": ("red box", "red key")}, "only", "pick up red key"),
        ("pick up red key",),
    ),
    "two rooms, the wanted key is hidden in the box of its locked door's colour": (
        two_rooms(True, ("blue ball", "red box"), (), mission="pick up red key"),
        ("toggle red box", "pick up red key"),
    ),
    "one room, toggle a door standing in the room": (
        Scene(ONE, (), {"only": ("green door", "grey box")}, "only", "toggle green door"),
        ("toggle green door",),
    ),
    "two rooms, unlocked door": (two_rooms(False, ("red key",), ("goal",)), ("go to goal",)),
    "two rooms, locked door, key beside the robot": (
        two_rooms(True, ("blue ball", "red key"), ("goal",)),
        ("pick up red key", "toggle red door", "go to goal"),
    ),
    "two rooms, locked door, key boxed": (
        two_rooms(True, ("red box", "blue ball"), ("goal",)),
        ("toggle red box", "pick up red key", "toggle red door", "go to goal"),
    ),
    "two rooms, goal on the robot's side of a locked door": (
        two_rooms(True, ("goal", "red key"), ()),
        ("go to goal",),
    ),
    "two rooms, already holding the key": (
        two_rooms(True, (), ("goal",), carrying="red key"),
        ("toggle red door", "go to goal"),
    ),
    "two rooms, go to an object behind the locked door": (
        two_rooms(True, ("red key",), ("blue ball",), mission="go to blue ball"),
        ("pick up red key", "toggle red door", "go to blue ball"),
    ),
    "two rooms, go to the locked door itself": (
        two_rooms(True, (), ("goal",), mission="go to red door"),
        ("go to red door",),
    ),
    "two rooms, toggle the locked door (needs its key)": (
        two_rooms(True, ("red key",), (), mission="toggle red door"),
        ("pick up red key", "toggle red door"),
    ),
    "three rooms, two locked doors, one key (paper multi_2)": (
        Scene(
            THREE,
            (
                Door(("upper left", "lower left"), "red", False),
                Door(("upper left", "right"), "yellow", True),
                Door(("lower left", "right"), "grey", True),
            ),
            {"upper left": ("goal",), "lower left": (), "right": ("grey box", "yellow key", "yellow ball")},
            "right",
            "go to goal",
        ),
        ("pick up yellow key", "toggle yellow door", "go to goal"),
    ),
    "four rooms, the second key lies in the intermediate room": (
        Scene(
            FOUR,
            (
                Door(("upper left", "lower left"), "red", True),
                Door(("upper right", "lower right"), "blue", True),
                Door(("upper left", "upper right"), "green", True),
                Door(("lower left", "lower right"), "purple", True),
            ),
            {"upper left": ("red key",), "lower left": ("purple box",), "upper right": (), "lower right": ("goal",)},
            "upper left",
            "go to goal",
        ),
        ("pick up red key", "toggle red door", "toggle purple box", "pick up purple key", "toggle purple door", "go to goal"),
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_hand_built_scenes(name):
    scene, expected = CASES[name]
    assert shortest_plan(scene) == expected
    assert verify(expected, scene).ok
    if scene.carrying is None:  # the text cannot say what the robot holds
        result = SymbolicPlanner().plan(scene_text(scene).lower())
        assert result.steps == expected and result.path == "symbolic" and result.ok


def test_unsolvable_scenes_have_no_plan():
    no_key = two_rooms(True, ("blue ball",), ("goal",))
    assert shortest_plan(no_key) is None
    hands_full = Scene(ONE, (), {"only": ("red key",)}, "only", "pick up red key", carrying="blue ball")
    assert shortest_plan(hands_full) is None
    result = SymbolicPlanner().plan(scene_text(no_key))
    assert not result.ok and result.steps is None and "no plan" in result.error


def test_known_box_contents_override_the_assumption():
    """A box known to be empty is never opened for a key; unknown contents follow the generator's rule."""
    scene = two_rooms(True, ("red box",), ("goal",))
    assert shortest_plan(scene) == ("toggle red box", "pick up red key", "toggle red door", "go to goal")
    empty = two_rooms(True, ("red box",), ("goal",), box_contents={"blue": "key"})
    assert shortest_plan(empty) is None
    listed_key = two_rooms(True, ("red box",), ("red key", "goal"))
    assert "red box" not in world_of(listed_key).hidden  # the red key is listed, so the box cannot hold it
    assert shortest_plan(listed_key) is None
    one_room = Scene(ONE, (), {"only": ("blue ball", "red box")}, "only", "pick up red key")
    assert world_of(one_room).hidden == {} and shortest_plan(one_room) is None  # no locked red door: no red key hidden
    unlocked = two_rooms(False, ("red box",), ("goal",), mission="pick up red key")
    assert world_of(unlocked).hidden == {}


def test_paper_scenes_give_the_expected_plans():
    for paper in paper_scenes():
        assert SymbolicPlanner().plan(paper.text.lower()).steps == paper.expected, paper.id


def test_tie_break_follows_description_order():
    """multi_6 has two symmetric 6-step routes: the earlier-listed yellow box wins; swap them and purple wins."""
    paper = next(p for p in paper_scenes() if p.id == "multi_6")
    assert shortest_plan(parse_scene(paper.text)) == paper.expected
    swapped = paper.text.replace("- yellow box\n- purple box", "- purple box\n- yellow box")
    assert shortest_plan(parse_scene(swapped)) == paper.also_accepted[0]


def _valid_plans(scene, steps, length):
    world = world_of(scene)
    for prefix in itertools.product(steps, repeat=length):
        state = initial_state(world)
        for step in prefix + (scene.mission,):
            state = apply(world, state, step)
            if isinstance(state, Reason):
                break
        else:
            yield prefix + (scene.mission,)


@settings(max_examples=150, deadline=None)
@given(scenes(), st.booleans())
def test_plan_is_valid_and_no_shorter_plan_exists(scene, go_to_goal):
    if go_to_goal:
        scene = Scene(scene.rooms, scene.doors, scene.objects, scene.agent_room, "go to goal")
    plan = shortest_plan(scene)
    world = world_of(scene)
    steps = candidate_steps(world)
    if plan is None:
        # no plan of up to 4 state-changing steps either (the search space is small)
        for length in range(5):
            assert next(_valid_plans(scene, steps, length), None) is None
        return
    assert verify(plan, scene).ok
    assert plan == shortest_plan(scene)  # deterministic
    for length in range(len(plan) - 1):
        assert next(_valid_plans(scene, steps, length), None) is None
    # the restriction to state-changing steps loses nothing: no shorter plan over the whole vocabulary
    for length in range(min(len(plan) - 1, 2)):
        assert next(_valid_plans(scene, MISSIONS, length), None) is None
