"""The reach line: the rooms it lists are the ones the world's rules let the robot walk to, in a door-by-door order."""

import dataclasses

import pytest
from hypothesis import given, settings

from jaxgrid.scene import Door, Scene
from planner.base import format_plan, parse_plan
from planner.reach import format_answer, format_reach, reachable_rooms, read_reach
from planner.symbolic import shortest_plan
from planner_strategies import scenes

FOUR = ("upper left", "lower left", "upper right", "lower right")


def test_the_line_follows_unlocked_doors_through_a_third_room():
    doors = (Door(FOUR[0:2], "red", True), Door(FOUR[2:4], "grey", False),
             Door((FOUR[0], FOUR[2]), "green", False), Door((FOUR[1], FOUR[3]), "blue", True))  # fmt: skip
    scene = Scene(FOUR, doors, {room: () for room in FOUR} | {"upper left": ("goal",)}, "lower right", "go to goal")
    assert reachable_rooms(scene) == ("lower right", "upper right", "upper left")  # lower left: behind locked doors
    assert format_answer(scene, ("go to goal",), "reach") == "reach: lower right, upper right, upper left\n1. go to goal"
    assert format_answer(scene, ("go to goal",), "plan") == "1. go to goal"
    # two rooms joined at once: the scene's order decides (lower left is described before upper right)
    doors = (Door(FOUR[0:2], "red", False), Door(FOUR[2:4], "grey", False),
             Door((FOUR[0], FOUR[2]), "green", False), Door((FOUR[1], FOUR[3]), "blue", True))  # fmt: skip
    scene = dataclasses.replace(scene, doors=doors, agent_room="upper left")
    assert reachable_rooms(scene) == ("upper left", "lower left", "upper right", "lower right")
    with pytest.raises(ValueError, match="answer_format"):
        format_answer(scene, ("go to goal",), "think")


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_the_rooms_are_the_closure_over_unlocked_doors_each_joined_to_an_earlier_one(scene):
    rooms = reachable_rooms(scene)
    assert rooms[0] == scene.agent_room and len(set(rooms)) == len(rooms)
    open_pairs = [set(d.rooms) for d in scene.doors if not d.locked]
    for i, room in enumerate(rooms[1:], 1):
        assert any(room in pair and pair - {room} <= set(rooms[:i]) for pair in open_pairs)
    # closed: no unlocked door leads out of the listed rooms
    assert not any(len(pair & set(rooms)) == 1 for pair in open_pairs)


@settings(max_examples=300, deadline=None)
@given(scenes(missions=("go to goal",)))
def test_the_goal_is_one_step_away_exactly_when_its_room_is_listed(scene):
    """The line carries what the first step needs: the symbolic planner's own rules agree with it."""
    goal_room = next((room for room, items in scene.objects.items() if "goal" in items), None)
    plan = shortest_plan(dataclasses.replace(scene, carrying=None))
    if goal_room is None or plan is None:
        return
    assert (len(plan) == 1) == (goal_room in reachable_rooms(scene))


def test_plans_parse_the_same_with_or_without_the_line():
    plan = ("pick up red key", "toggle red door", "go to goal")
    answer = format_reach(("left", "right")) + "\n" + format_plan(plan)
    assert parse_plan(answer) == parse_plan(format_plan(plan)) == plan
    assert read_reach(answer) == ("left", "right") and read_reach("\n Reach: only\n1. go to goal") == ("only",)
    assert read_reach(format_plan(plan)) is None
