"""The compact prompt's scene formats (planner/prompt.py): "doors_by_room" moves the door lines into the rooms
and loses nothing; unknown formats are refused."""

import re

import pytest
from hypothesis import given, settings

from jaxgrid.scene import scene_text
from planner.prompt import COMPACT_SYSTEM, compact_messages, doors_by_room, model_scene
from planner_strategies import scenes

DOOR_ITEM = re.compile(r"- (locked|unlocked) (\w+) door to the (.+) room$")


def read_back(text: str) -> tuple:
    """(rooms' items in order, robot room, doors as {(frozenset(rooms), colour, locked)}, mission) of a
    doors_by_room text: the facts a reader of it has."""
    lines = text.split("\n")
    assert lines[0] == "The scene contains:" and lines[-1].startswith("Mission: ")
    items, doors, room, robot = {}, set(), None, None
    for line in lines[2:-1]:
        assert not line.startswith("There is"), line
        if line.endswith(" room contains:"):
            room = line[: -len(" room contains:")].lower()
            items[room] = []
        elif line == "- robot":
            robot = room
        elif (door := DOOR_ITEM.match(line)) is not None:
            locked, colour, other = door.groups()
            doors.add((frozenset((room, other)), colour, locked == "locked", room))
        else:
            items[room].append(line[2:])
    return items, robot, doors, lines[-1][len("Mission: "):]


@settings(max_examples=200, deadline=None)
@given(scenes(room_counts=(2, 3, 4)))
def test_doors_by_room_lists_every_door_in_both_its_rooms_and_keeps_every_other_fact(scene):
    text = doors_by_room(scene_text(scene))
    items, robot, doors, mission = read_back(text)
    assert list(items) == list(scene.rooms) and robot == scene.agent_room and mission == scene.mission
    assert all(tuple(items[r]) == tuple(scene.objects.get(r, ())) for r in scene.rooms)
    expected = {(frozenset(d.rooms), d.colour, d.locked, r) for d in scene.doors for r in d.rooms}
    assert doors == expected  # each door once in each of its two rooms, naming the room on its other side


@settings(max_examples=50, deadline=None)
@given(scenes(room_counts=(1,)))
def test_one_room_scenes_are_unchanged(scene):
    assert doors_by_room(scene_text(scene)) == scene_text(scene)


def test_compact_messages_write_the_scene_in_the_asked_format():
    from planner.paper import paper_scenes

    text = paper_scenes()[14].text
    plain, rooms = compact_messages(text), compact_messages(text, "doors_by_room")
    assert plain[0] == rooms[0] == {"role": "system", "content": COMPACT_SYSTEM}
    assert plain[1]["content"] == model_scene(text) and "there is a locked" in plain[1]["content"]
    assert rooms[1]["content"] == doors_by_room(text.upper()).lower() and "door to the" in rooms[1]["content"]
    with pytest.raises(ValueError, match="scene_format"):
        compact_messages(text, "doors")
