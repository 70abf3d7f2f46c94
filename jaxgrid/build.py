"""Hand-built states: a layout written out object by object, for tests and worked examples.

    state = build_state(
        n_rooms=2,
        doors=[Door(("left", "right"), "grey", locked=True)], door_cells=[(5, 4)],
        objects=[("goal", (2, 2)), ("green ball", (3, 7)), ("grey box", (8, 2), "key")],
        agent=((7, 5), 0),
        mission="go to goal",
    )

Objects are listed in the scene text in the order given (a box's hidden content is
listed right after it, and appears once the box is opened). Cells are (x, y).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from jaxgrid.constants import (
    COLOUR_TO_IDX,
    DOOR,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    DOOR_ROOMS,
    EMPTY,
    GOAL,
    GREEN,
    GREY,
    GRID_SIZE,
    MAX_DOORS,
    OBJECT_TO_IDX,
    ROOM_MAPS,
    ROOM_NAMES,
    WALL,
)
from jaxgrid.missions import mission_id
from jaxgrid.scene import Door
from jaxgrid.state import MAX_LISTED, EnvState


def _parse_item(item: str) -> tuple[int, int]:
    if item == "goal":
        return GOAL, GREEN
    parts = item.split()
    if len(parts) != 2 or parts[0] not in COLOUR_TO_IDX or parts[1] not in OBJECT_TO_IDX:
        raise ValueError(f"cannot build object {item!r}: expected '<colour> <key|ball|box|door>' or 'goal'")
    return OBJECT_TO_IDX[parts[1]], COLOUR_TO_IDX[parts[0]]


def build_state(
    n_rooms: int,
    objects: Sequence[tuple],
    agent: tuple[tuple[int, int], int],
    mission: str,
    doors: Sequence[Door] = (),
    door_cells: Sequence[tuple[int, int]] = (),
    door_open: Sequence[bool] | None = None,
    decoys: Sequence[tuple[str, tuple[int, int]]] = (),
    carrying: str | None = None,
    step_count: int = 0,
) -> EnvState:
    """One env's state. `objects` are (item, (x, y)) or ("<c> box", (x, y), "key") for a filled box;
    `decoys` are (colour, (x, y)) locked doors inside rooms, never listed."""
    if n_rooms not in ROOM_MAPS:
        raise ValueError(f"n_rooms must be 1-4, got {n_rooms}")
    pairs = DOOR_ROOMS[n_rooms]
    if len(doors) != len(pairs) or len(door_cells) != len(pairs):
        raise ValueError(f"{n_rooms} rooms need {len(pairs)} doors and door cells, got {len(doors)} and {len(door_cells)}")
    room_map = ROOM_MAPS[n_rooms]
    grid = np.where((room_map < 0)[..., None], [WALL, GREY, 0], [EMPTY, 0, 0]).astype(np.uint8)
    box_contents = np.zeros((GRID_SIZE, GRID_SIZE), np.uint8)
    names = ROOM_NAMES[n_rooms]
    door_pos = np.zeros((MAX_DOORS, 2), np.int32)
    open_flags = list(door_open) if door_open is not None else [False] * len(doors)
    for d, (door, cell, pair) in enumerate(zip(doors, door_cells, pairs)):
        if set(door.rooms) != {names[pair[0]], names[pair[1]]}:
            raise ValueError(f"door {d} must join {names[pair[0]]!r} and {names[pair[1]]!r}, got {door.rooms}")
        state = DOOR_LOCKED if door.locked else (DOOR_OPEN if open_flags[d] else DOOR_CLOSED)
        grid[cell] = (DOOR, COLOUR_TO_IDX[door.colour], state)
        door_pos[d] = cell
    listed = np.zeros((MAX_LISTED, 2), np.uint8)
    slot = 0
    for entry in objects:
        item, cell = entry[0], tuple(entry[1])
        obj_type, colour = _parse_item(item)
        if grid[cell][0] != EMPTY:
            raise ValueError(f"cell {cell} for {item!r} is not free")
        grid[cell] = (obj_type, colour, 0)
        listed[slot] = (obj_type, colour)
        slot += 1
        if len(entry) > 2 and entry[2]:
            box_contents[cell] = OBJECT_TO_IDX[entry[2]]
            listed[slot] = (OBJECT_TO_IDX[entry[2]], colour)
            slot += 1
    for colour, cell in decoys:
        grid[tuple(cell)] = (DOOR, COLOUR_TO_IDX[colour], DOOR_LOCKED)
    (ax, ay), direction = agent
    if grid[ax, ay][0] != EMPTY:
        raise ValueError(f"agent cell {(ax, ay)} is not free")
    carried = np.zeros(3, np.uint8)
    if carrying is not None:
        carried[:2] = _parse_item(carrying)
    return EnvState(
        grid=jnp.asarray(grid),
        box_contents=jnp.asarray(box_contents),
        agent_pos=jnp.array([ax, ay], jnp.int32),
        agent_dir=jnp.int32(direction),
        carrying=jnp.asarray(carried),
        step_count=jnp.int32(step_count),
        mission_id=jnp.int32(mission_id(mission)),
        toggled_target=jnp.bool_(False),
        n_rooms=jnp.int32(n_rooms),
        door_pos=jnp.asarray(door_pos),
        listed=jnp.asarray(listed),
    )
