"""Random structured scenes of every shape, for the planner tests (hypothesis and seeded).

One builder serves both: it takes a `pick(options)` and a `coin()` so hypothesis can
shrink its choices and plain tests can draw reproducible scenes from `random.Random`.
"""

from __future__ import annotations

import random

from hypothesis import strategies as st

from jaxgrid.constants import COLOURS, DOOR_ROOMS, ROOM_NAMES
from jaxgrid.missions import MISSIONS
from jaxgrid.scene import Door, Scene


def build_scene(pick, coin, room_counts=(1, 2, 3, 4), missions=MISSIONS) -> Scene:
    """A scene with unique (type, colour) objects, random locks, rooms, robot room and mission."""
    n_rooms = pick(room_counts)
    names = ROOM_NAMES[n_rooms]
    colours = list(COLOURS)
    door_colours = []
    for _ in DOOR_ROOMS[n_rooms]:
        door_colours.append(pick(tuple(c for c in colours if c not in door_colours)))
    doors = tuple(
        Door((names[a], names[b]), colour, coin()) for (a, b), colour in zip(DOOR_ROOMS[n_rooms], door_colours)
    )
    types = ("key", "ball", "box", "door") if n_rooms == 1 else ("key", "ball", "box")
    pool = [f"{c} {t}" for t in types for c in COLOURS if not (t == "door" and c in door_colours)]
    items = []
    for _ in range(pick(tuple(range(9)))):
        items.append(pick(tuple(i for i in pool if i not in items)))
    if coin():
        items.insert(pick(tuple(range(len(items) + 1))), "goal")
    rooms = [pick(names) for _ in items]
    objects = {name: tuple(i for i, r in zip(items, rooms) if r == name) for name in names}
    if n_rooms == 1 and "goal" in objects["only"]:  # the single-room text lists the goal last
        objects["only"] = tuple(i for i in objects["only"] if i != "goal") + ("goal",)
    return Scene(rooms=names, doors=doors, objects=objects, agent_room=pick(names), mission=pick(missions))


@st.composite
def scenes(draw, room_counts=(1, 2, 3, 4), missions=MISSIONS):
    """Hypothesis strategy over `build_scene`."""
    return build_scene(lambda options: draw(st.sampled_from(options)), lambda: draw(st.booleans()), room_counts, missions)


def random_scenes(n: int, seed: int = 0, **kw) -> list[Scene]:
    """`n` reproducible scenes from a seeded generator."""
    rng = random.Random(seed)
    return [build_scene(lambda options: rng.choice(list(options)), lambda: rng.random() < 0.5, **kw) for _ in range(n)]
