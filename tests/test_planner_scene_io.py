"""parse_scene is the exact inverse of jaxgrid's scene text, and rejects malformed text by line."""

import pytest
from hypothesis import given, settings

from jaxgrid.scene import Scene, scene_text
from planner.paper import paper_scenes
from planner.scene_io import SceneParseError, canonical_text, parse_scene
from planner_strategies import scenes


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_round_trip_of_every_shape(scene):
    text = scene_text(scene)
    assert parse_scene(text) == scene
    assert parse_scene(text.lower()) == scene  # the live LLM loop lower-cases the text
    assert parse_scene("  \n" + text.lower().replace("\n", "  \n") + "\n\n") == scene
    assert canonical_text(text.lower()) == text


def test_paper_scenes_are_canonical_and_complete():
    scenes_ = paper_scenes()
    assert len(scenes_) == 15 and sum(s.scored_by_paper for s in scenes_) == 14
    for paper in scenes_:
        assert canonical_text(paper.text) == paper.text
        scene = parse_scene(paper.text)
        assert scene.mission == paper.expected[-1]


def test_paper_data_matches_the_shared_source():
    """The data files are the paper scenes of ../shared/paper_scenes.json, converted."""
    import json
    from pathlib import Path

    source = Path(__file__).resolve().parents[1].parent / "shared" / "paper_scenes.json"
    if not source.exists():
        pytest.skip(f"{source} is not present")
    original = {s["id"]: s for s in json.loads(source.read_text())["scenes"]}
    for paper in paper_scenes():
        entry = original[paper.id]
        scene = parse_scene(paper.text)
        assert list(paper.expected) == entry["expected_plan"]
        assert [d.colour for d in scene.doors] == [d["colour"] for d in entry["doors"]]
        assert [d.locked for d in scene.doors] == [d["locked"] for d in entry["doors"]]
        for room, items in entry["rooms"].items():
            assert list(scene.objects[room]) == [i for i in items if i != "robot"]
            assert ("robot" in items) == (scene.agent_room == room and scene.n_rooms > 1)


def test_four_room_scene_parses_to_structure():
    text = next(p.text for p in paper_scenes() if p.id == "multi_4")
    scene = parse_scene(text.lower())
    assert isinstance(scene, Scene)
    assert scene.agent_room == "upper left"
    assert [(d.rooms, d.colour, d.locked) for d in scene.doors] == [
        (("upper left", "lower left"), "red", True),
        (("upper right", "lower right"), "yellow", False),
        (("upper left", "upper right"), "green", True),
        (("lower left", "lower right"), "purple", True),
    ]
    assert scene.objects["lower left"] == ("goal", "purple key")
    assert scene.box_contents == {}


def test_paper_style_single_room_example_without_header():
    """The paper's own few-shot examples omit 'Only one room.' and end with a stray apostrophe."""
    scene = parse_scene("The scene contains:\n- red ball\n- goal\nMission: go to goal'")
    assert scene.rooms == ("only",) and scene.objects["only"] == ("red ball", "goal")
    assert scene.mission == "go to goal"


GOOD = "The scene contains:\nTwo rooms. Left and right.\nThere is a locked red door between the rooms\nLeft room contains:\n- robot\n- red key\nRight room contains:\n- goal\nMission: go to goal"


@pytest.mark.parametrize(
    "bad, line_or_phrase",
    [
        ("", "empty"),
        (GOOD.replace("The scene contains:", "A scene:"), "line 1"),
        (GOOD.replace("Two rooms. Left and right.", "Five rooms."), "line 2"),
        (GOOD.replace("locked red door", "locked pink door"), "line 3"),
        (GOOD.replace("- red key", "- red lamp"), "line 6"),
        (GOOD.replace("- red key", "- red key\n- red key"), "listed twice"),
        (GOOD.replace("- goal", "- red door"), "listed twice"),
        (GOOD.replace("Right room", "Upper room"), "unknown room"),
        (GOOD.replace("Mission: go to goal", "Mission: fly away"), "unknown mission"),
        (GOOD.replace("\nMission: go to goal", ""), "no 'Mission:' line"),
        (GOOD.replace("- robot\n", ""), "robot"),
        (GOOD.replace("There is a locked red door between the rooms\n", ""), "no door"),
        (GOOD.replace("Right room contains:\n- goal\n", ""), "no right room"),
        (GOOD + "\n- extra", "after the 'Mission:'"),
        (GOOD.replace("- robot", "robot here"), "line 5"),
    ],
)
def test_malformed_text_names_the_problem(bad, line_or_phrase):
    with pytest.raises(ValueError, match=line_or_phrase):
        parse_scene(bad)


def test_three_room_door_between_unconnected_rooms_is_rejected():
    text = next(p.text for p in paper_scenes() if p.id == "multi_2")
    with pytest.raises(SceneParseError, match="line 3"):
        parse_scene(text.replace("upper left and lower left", "upper left and upper left"))
