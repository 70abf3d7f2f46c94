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


OBJECT_TYPES = ("key", "ball", "box")  # what stands in a room (with the goal) and what the agent can carry


def _parse_item(item: str, what: str = "object", types=OBJECT_TYPES, goal: bool = True) -> tuple[int, int]:
    if goal and item == "goal":
        return GOAL, GREEN
    parts = item.split() if isinstance(item, str) else []
    if len(parts) != 2 or parts[0] not in COLOUR_TO_IDX or parts[1] not in types:
        kinds = "|".join(types)
        raise ValueError(f"cannot build {what} {item!r}: expected '<colour> <{kinds}>'" + (" or 'goal'" if goal else "")
                         + f" with a colour of {', '.join(COLOUR_TO_IDX)}")  # fmt: skip
    return OBJECT_TO_IDX[parts[1]], COLOUR_TO_IDX[parts[0]]


def _cell(cell, what: str) -> tuple[int, int]:
    """(x, y) inside the grid, or a ValueError naming `what` (NumPy would wrap a negative index)."""
    try:
        x, y = (int(v) for v in cell)
        ok = all(float(v) == int(v) for v in cell)
    except (TypeError, ValueError):
        ok = False
    if not ok or not (0 <= x < GRID_SIZE and 0 <= y < GRID_SIZE):
        raise ValueError(f"{what}: cell {cell!r} is not an integer (x, y) inside the {GRID_SIZE}x{GRID_SIZE} grid")
    return x, y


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
    `decoys` are (colour, (x, y)) locked doors inside rooms, never listed.

    Checked here, outside jit (a ValueError names the bad input): cells inside the grid and free,
    items of the world's types and colours (key, ball, box, goal; a carried key, ball or box), at
    most `MAX_LISTED` listed objects (a filled box counts twice), decoys on a free cell of a
    room's interior, the agent's direction 0-3 (right, down, left, up)."""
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
        if door.colour not in COLOUR_TO_IDX:
            raise ValueError(f"door {d}: unknown colour {door.colour!r}; expected one of {', '.join(COLOUR_TO_IDX)}")
        cell = _cell(cell, f"door {d}")
        state = DOOR_LOCKED if door.locked else (DOOR_OPEN if open_flags[d] else DOOR_CLOSED)
        grid[cell] = (DOOR, COLOUR_TO_IDX[door.colour], state)
        door_pos[d] = cell
    listed = np.zeros((MAX_LISTED, 2), np.uint8)
    slot = 0
    n_listed = sum(1 + bool(len(entry) > 2 and entry[2]) for entry in objects)
    if n_listed > MAX_LISTED:
        raise ValueError(f"{n_listed} listed objects (a filled box counts twice); the state lists at most {MAX_LISTED}")
    for entry in objects:
        item = entry[0]
        obj_type, colour = _parse_item(item)
        cell = _cell(entry[1], repr(item))
        if grid[cell][0] != EMPTY:
            raise ValueError(f"cell {cell} for {item!r} is not free")
        grid[cell] = (obj_type, colour, 0)
        listed[slot] = (obj_type, colour)
        slot += 1
        if len(entry) > 2 and entry[2]:
            if obj_type != OBJECT_TO_IDX["box"] or entry[2] not in OBJECT_TYPES:
                raise ValueError(f"{item!r} cannot hold {entry[2]!r}: only a box holds a key, ball or box")
            box_contents[cell] = OBJECT_TO_IDX[entry[2]]
            listed[slot] = (OBJECT_TO_IDX[entry[2]], colour)
            slot += 1
    for colour, cell in decoys:
        if colour not in COLOUR_TO_IDX:
            raise ValueError(f"decoy door: unknown colour {colour!r}; expected one of {', '.join(COLOUR_TO_IDX)}")
        cell = _cell(cell, f"{colour} decoy door")
        if room_map[cell] < 0:
            raise ValueError(f"{colour} decoy door at {cell}: not inside a room (a wall or door cell)")
        if grid[cell][0] != EMPTY:
            raise ValueError(f"{colour} decoy door at {cell}: the cell holds an object")
        grid[cell] = (DOOR, COLOUR_TO_IDX[colour], DOOR_LOCKED)
    (ax, ay), direction = _cell(agent[0], "agent"), agent[1]
    if isinstance(direction, (bool, np.bool_)) or not isinstance(direction, (int, np.integer)) or not 0 <= direction <= 3:
        raise ValueError(f"agent direction must be an integer 0-3 (right, down, left, up), got {direction!r}")
    if grid[ax, ay][0] != EMPTY:
        raise ValueError(f"agent cell {(ax, ay)} is not free")
    carried = np.zeros(3, np.uint8)
    if carrying is not None:
        carried[:2] = _parse_item(carrying, "carried object", goal=False)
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
