"""Scene text: exact strings for hand-built 1-4 room scenes, and the current-state view."""

from __future__ import annotations

import numpy as np
import pytest
from jaxgrid_layouts import generated, take

import jaxgrid
from jaxgrid.build import build_state
from jaxgrid.constants import PICKUP, TOGGLE
from jaxgrid.scene import Door

TABLE3 = """The scene contains:
Two rooms. Left and right.
There is a locked grey door between the rooms
Left room contains:
- goal
- green ball
- yellow key
Right room contains:
- robot
- grey box
- red key
- grey ball
Mission: go to goal"""


def table3_state(**kw):
    return build_state(
        n_rooms=2,
        doors=[Door(("left", "right"), "grey", locked=True)],
        door_cells=[(5, 4)],
        objects=[("goal", (2, 2)), ("green ball", (3, 7)), ("yellow key", (1, 8)),
                 ("grey box", (8, 2), "key"), ("red key", (7, 8)), ("grey ball", (9, 6))],
        agent=((7, 2), 0),  # facing the grey box at (8, 2)
        mission="go to goal",
        **kw,
    )


def test_two_rooms_matches_paper_table3():
    assert jaxgrid.describe(table3_state()) == TABLE3


def test_single_room_lists_objects_then_goal_and_no_robot():
    state = build_state(
        n_rooms=1,
        objects=[("goal", (2, 2)), ("yellow key", (4, 4)), ("grey ball", (6, 6)), ("green box", (8, 8))],
        agent=((5, 5), 1),
        mission="pick up green box",
        decoys=[("purple", (3, 7))],
    )
    assert jaxgrid.describe(state) == (
        "The scene contains:\nOnly one room.\n- yellow key\n- grey ball\n- green box\n- goal\nMission: pick up green box"
    )


def test_three_rooms_paper_multi_2():
    state = build_state(
        n_rooms=3,
        doors=[Door(("upper left", "lower left"), "red", False), Door(("upper left", "right"), "yellow", True),
               Door(("lower left", "right"), "grey", True)],
        door_cells=[(2, 5), (5, 3), (5, 7)],
        objects=[("goal", (2, 2)), ("grey box", (7, 2)), ("yellow key", (8, 8)), ("yellow ball", (9, 4))],
        agent=((7, 6), 3),
        mission="go to goal",
    )
    assert jaxgrid.describe(state) == """The scene contains:
Three rooms. Upper left, lower left and right.
There is an unlocked red door between the upper left and lower left rooms.
There is a locked yellow door between the upper left and right rooms.
There is a locked grey door between the lower left and right rooms.
Upper left room contains:
- goal
Lower left room contains:
Right room contains:
- robot
- grey box
- yellow key
- yellow ball
Mission: go to goal"""


def test_four_rooms_paper_multi_4():
    state = build_state(
        n_rooms=4,
        doors=[Door(("upper left", "lower left"), "red", True), Door(("upper right", "lower right"), "yellow", False),
               Door(("upper left", "upper right"), "green", True), Door(("lower left", "lower right"), "purple", True)],
        door_cells=[(2, 5), (8, 5), (5, 2), (5, 8)],
        objects=[("green box", (1, 1), "key"), ("red box", (3, 3), "key"), ("goal", (2, 8)), ("purple key", (4, 9)),
                 ("red ball", (7, 1)), ("grey key", (9, 9)), ("blue box", (7, 7))],
        agent=((1, 3), 0),
        mission="go to goal",
    )
    assert jaxgrid.describe(state) == """The scene contains:
Four rooms. Upper left, lower left, upper right and lower right.
There is a locked red door between the upper left and lower left rooms.
There is an unlocked yellow door between the upper right and lower right rooms.
There is a locked green door between the upper left and upper right rooms.
There is a locked purple door between the lower left and lower right rooms.
Upper left room contains:
- robot
- green box
- red box
Lower left room contains:
- goal
- purple key
Upper right room contains:
- red ball
Lower right room contains:
- grey key
- blue box
Mission: go to goal"""


@pytest.mark.slow
def test_current_state_reveals_opened_box_and_drops_carried_objects():
    params = jaxgrid.EnvParams(hierarchical=True)
    state = table3_state()
    state, *_ = jaxgrid.step(None, state, TOGGLE, params)  # open the grey box: the grey key appears
    text = jaxgrid.describe(state)
    assert "- grey box" not in text and "- grey key" in text
    scene = jaxgrid.scene_from_state(state)
    assert scene.objects["right"] == ("grey key", "red key", "grey ball") and scene.carrying is None
    state, *_ = jaxgrid.step(None, state, PICKUP, params)
    scene = jaxgrid.scene_from_state(state)
    assert scene.carrying == "grey key" and "grey key" not in scene.objects["right"]


def test_structured_scene_fields():
    scene = jaxgrid.scene_from_state(table3_state())
    assert scene.rooms == ("left", "right") and scene.agent_room == "right" and scene.goal_room == "left"
    assert scene.doors == (Door(("left", "right"), "grey", True),)
    assert scene.box_contents == {"grey": "key"}
    assert jaxgrid.scene_text(scene) == TABLE3


@pytest.mark.slow
@pytest.mark.parametrize("task", ["all", "complex"])
def test_generated_scene_text_lists_every_visible_object_once(task):
    params = jaxgrid.params_for_task(task, room_counts=(1, 2, 3, 4) if task == "all" else (2, 3, 4))
    states = generated(params, 5, 64)  # the generator test's compile for these params
    for i in range(64):
        state = take(states, i)
        text = jaxgrid.describe(state)
        scene = jaxgrid.scene_from_state(state)
        items = [item for room in scene.rooms for item in scene.objects[room]]
        grid = np.asarray(state.grid)
        n_pickable_or_goal = int(np.isin(grid[..., 0], (5, 6, 7, 8)).sum())
        assert len(items) == len(set(items)) == n_pickable_or_goal, text
        assert text.count("- robot") == (scene.n_rooms > 1)
        assert text.endswith(f"Mission: {jaxgrid.MISSIONS[int(state.mission_id)]}")
        jaxgrid.tokenize(text, length=4096)  # the whole text stays inside the 32-symbol vocabulary
