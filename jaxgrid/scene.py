"""The planner's view of a world: a structured `Scene` and its text (SPEC Part B 2).

`scene_from_state` reads a (single, unbatched) `EnvState` on the host; `scene_text`
renders the original's exact description format; `describe` is the two together.
The text lists what is visible to a planner: a key inside a box appears only as its
box, and open/closed state and positions are never described. `Scene.box_contents`
keeps the hidden truth for verifiers and oracles; it is not part of the text.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxgrid.constants import (
    BOX,
    COLOURS,
    DOOR,
    DOOR_LOCKED,
    DOOR_ROOMS,
    EMPTY,
    GOAL,
    OBJECT_NAMES,
    ROOM_MAPS,
    ROOM_NAMES,
)
from jaxgrid.missions import MISSIONS

HEADERS = {
    1: "Only one room.",
    2: "Two rooms. Left and right.",
    3: "Three rooms. Upper left, lower left and right.",
    4: "Four rooms. Upper left, lower left, upper right and lower right.",
}


@dataclass(frozen=True)
class Door:
    """A between-room door: the two rooms it joins (description order), colour, lock state."""

    rooms: tuple[str, str]
    colour: str
    locked: bool


@dataclass(frozen=True)
class Scene:
    """Rooms, doors and the objects in each room, as a planner sees them.

    `objects[room]` lists items as "<colour> <type>" or "goal", in description order
    (without the robot). `box_contents` maps a box colour to the type hidden in it
    ("key"); `carrying` is the held item or None.
    """

    rooms: tuple[str, ...]
    doors: tuple[Door, ...]
    objects: dict[str, tuple[str, ...]]
    agent_room: str
    mission: str
    box_contents: dict[str, str] = field(default_factory=dict)
    carrying: str | None = None

    @property
    def n_rooms(self) -> int:
        return len(self.rooms)

    @property
    def goal_room(self) -> str | None:
        return next((room for room in self.rooms if "goal" in self.objects.get(room, ())), None)


def _door_line(door: Door, n_rooms: int) -> str:
    lock = "a locked" if door.locked else "an unlocked"
    if n_rooms == 2:
        return f"There is {lock} {door.colour} door between the rooms"  # no final period (original)
    return f"There is {lock} {door.colour} door between the {door.rooms[0]} and {door.rooms[1]} rooms."


def scene_text(scene: Scene) -> str:
    """The original's scene description, byte for byte (capitalised; no trailing newline)."""
    lines = ["The scene contains:", HEADERS[scene.n_rooms]]
    if scene.n_rooms == 1:
        lines += [f"- {item}" for item in scene.objects.get(scene.rooms[0], ())]
    else:
        lines += [_door_line(door, scene.n_rooms) for door in scene.doors]
        for room in scene.rooms:
            lines += room_lines(scene, room)
    lines.append(f"Mission: {scene.mission}")
    return "\n".join(lines)


def room_lines(scene: Scene, room: str) -> list[str]:
    """One room's block of a several-room scene text: its "... room contains:" line, the robot, its items."""
    lines = [f"{room[0].upper()}{room[1:]} room contains:"]
    if room == scene.agent_room:
        lines.append("- robot")
    return lines + [f"- {item}" for item in scene.objects.get(room, ())]


def _item_name(obj_type: int, colour: int) -> str:
    return "goal" if obj_type == GOAL else f"{COLOURS[colour]} {OBJECT_NAMES[obj_type]}"


def scene_from_state(state) -> Scene:
    """Structured scene of the *current* state of one env (host-side, NumPy).

    Objects are listed in the layout's placement order (keys for locked doors, the
    goal, random objects); each is looked up on the grid by its unique (type, colour),
    so moved objects are listed in the room they are in now, carried ones not at all,
    and a key revealed by opening its box appears where the box was.
    """
    grid = np.asarray(state.grid)
    if grid.ndim != 3:
        raise ValueError(f"scene_from_state expects one env's state, got a grid of shape {grid.shape}")
    n_rooms = int(state.n_rooms)
    room_map = ROOM_MAPS[n_rooms]
    names = ROOM_NAMES[n_rooms]
    where = {}
    for x, y in zip(*np.nonzero(grid[..., 0] > EMPTY)):
        where[(int(grid[x, y, 0]), int(grid[x, y, 1]))] = (x, y)

    objects: dict[str, list[str]] = {room: [] for room in names}
    single = n_rooms == 1
    goal_item = None
    for obj_type, colour in np.asarray(state.listed):
        obj_type, colour = int(obj_type), int(colour)
        if obj_type == EMPTY or (obj_type, colour) not in where:
            continue
        x, y = where[(obj_type, colour)]
        if room_map[x, y] < 0:
            continue  # an object dropped in a doorway belongs to no room
        room = names[room_map[x, y]]
        if single and obj_type == GOAL:
            goal_item = room  # the single-room text lists the goal last
            continue
        objects[room].append(_item_name(obj_type, colour))
    if goal_item is not None:
        objects[goal_item].append("goal")

    doors = []
    for d, (a, b) in enumerate(DOOR_ROOMS[n_rooms]):
        x, y = np.asarray(state.door_pos)[d]
        doors.append(
            Door(
                rooms=(names[a], names[b]),
                colour=COLOURS[int(grid[x, y, 1])],
                locked=bool(grid[x, y, 0] == DOOR and grid[x, y, 2] == DOOR_LOCKED),
            )
        )
    box_contents = {
        COLOURS[int(grid[x, y, 1])]: OBJECT_NAMES[int(state.box_contents[x, y])]
        for x, y in zip(*np.nonzero((grid[..., 0] == BOX) & (np.asarray(state.box_contents) > 0)))
    }
    carry_type, carry_colour = int(state.carrying[0]), int(state.carrying[1])
    ax, ay = (int(v) for v in np.asarray(state.agent_pos))
    return Scene(
        rooms=names,
        doors=tuple(doors),
        objects={room: tuple(items) for room, items in objects.items()},
        agent_room=names[max(int(room_map[ax, ay]), 0)],
        mission=MISSIONS[int(state.mission_id)],
        box_contents=box_contents,
        carrying=None if carry_type <= EMPTY else _item_name(carry_type, carry_colour),
    )


def describe(state) -> str:
    """Scene text of one env's current state (SPEC Part B 2 format)."""
    return scene_text(scene_from_state(state))
