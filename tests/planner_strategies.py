"""Hypothesis strategies for structured scenes of every shape (shared by the planner tests)."""

from __future__ import annotations

from hypothesis import strategies as st

from jaxgrid.constants import COLOURS, DOOR_ROOMS, ROOM_NAMES
from jaxgrid.missions import MISSIONS
from jaxgrid.scene import Door, Scene


@st.composite
def scenes(draw, room_counts=(1, 2, 3, 4), missions=MISSIONS):
    """Scenes with unique (type, colour) objects, random locks, rooms and mission."""
    n_rooms = draw(st.sampled_from(room_counts))
    names = ROOM_NAMES[n_rooms]
    door_colours = draw(st.permutations(COLOURS))[: len(DOOR_ROOMS[n_rooms])]
    doors = tuple(
        Door((names[a], names[b]), colour, draw(st.booleans()))
        for (a, b), colour in zip(DOOR_ROOMS[n_rooms], door_colours)
    )
    types = ("key", "ball", "box", "door") if n_rooms == 1 else ("key", "ball", "box")
    pool = [f"{c} {t}" for t in types for c in COLOURS if not (t == "door" and c in door_colours)]
    items = draw(st.lists(st.sampled_from(pool), unique=True, max_size=8))
    if draw(st.booleans()):
        items.append("goal")
    items = draw(st.permutations(items))
    rooms = [draw(st.sampled_from(names)) for _ in items]
    objects = {name: tuple(i for i, r in zip(items, rooms) if r == name) for name in names}
    if n_rooms == 1 and "goal" in objects["only"]:  # the single-room text lists the goal last
        objects["only"] = tuple(i for i in objects["only"] if i != "goal") + ("goal",)
    return Scene(
        rooms=names,
        doors=doors,
        objects=objects,
        agent_room=draw(st.sampled_from(names)),
        mission=draw(st.sampled_from(missions)),
    )
