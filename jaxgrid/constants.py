"""MiniGrid's integer codes and the fixed geometry of the 11x11 multi-room world.

Everything here is a plain Python / NumPy constant: it is baked into jitted code as
a literal, never traced.
"""

from __future__ import annotations

import numpy as np

GRID_SIZE = 11
VIEW_SIZE = 7
MAX_STEPS = GRID_SIZE * GRID_SIZE  # 121, the original's episode budget
MAX_DOORS = 4  # between-room doors (4 rooms have 4)
MAX_ROOMS = 4

# --- MiniGrid object codes (minigrid.core.constants.OBJECT_TO_IDX) ---------------
UNSEEN, EMPTY, WALL, FLOOR, DOOR, KEY, BALL, BOX, GOAL, LAVA, AGENT = range(11)
OBJECT_NAMES = ("unseen", "empty", "wall", "floor", "door", "key", "ball", "box", "goal", "lava", "agent")
OBJECT_TO_IDX = {name: i for i, name in enumerate(OBJECT_NAMES)}

# --- MiniGrid colour codes (COLOR_TO_IDX) ------------------------------------------
COLOURS = ("red", "green", "blue", "purple", "yellow", "grey")
COLOUR_TO_IDX = {name: i for i, name in enumerate(COLOURS)}
NUM_COLOURS = len(COLOURS)
GREEN = COLOUR_TO_IDX["green"]
GREY = COLOUR_TO_IDX["grey"]

# --- Door state channel (STATE_TO_IDX) ---------------------------------------------
DOOR_OPEN, DOOR_CLOSED, DOOR_LOCKED = 0, 1, 2

# --- Actions -----------------------------------------------------------------------
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)
NUM_ACTIONS = 7
ACTION_NAMES = ("left", "right", "forward", "pickup", "drop", "toggle", "done")

# Direction 0 = +x (right), 1 = +y (down), 2 = -x, 3 = -y (MiniGrid DIR_TO_VEC).
DIR_TO_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int32)

# The pickable object types that the random-object pool draws from, in pool order.
POOL_TYPES = (KEY, BALL, BOX)
NUM_POOL = len(POOL_TYPES) * NUM_COLOURS  # 18 (type, colour) pairs


# --- Room geometry -------------------------------------------------------------------
# Room names in description order, per room count (SPEC Part B 2).
ROOM_NAMES: dict[int, tuple[str, ...]] = {
    1: ("only",),
    2: ("left", "right"),
    3: ("upper left", "lower left", "right"),
    4: ("upper left", "lower left", "upper right", "lower right"),
}
# Between-room doors per room count, in description order: (room a, room b) indices.
DOOR_ROOMS: dict[int, tuple[tuple[int, int], ...]] = {
    1: (),
    2: ((0, 1),),
    3: ((0, 1), (0, 2), (1, 2)),  # h (UL|LL), vu (UL|R), vl (LL|R)
    4: ((0, 1), (2, 3), (0, 2), (1, 3)),  # hl (UL|LL), hr (UR|LR), vu (UL|UR), vl (LL|LR)
}
# Candidate cells (x, y) of each door, per room count, in the same order.
_COL = [(5, j) for j in range(1, 10)]
DOOR_CANDIDATES: dict[int, tuple[tuple[tuple[int, int], ...], ...]] = {
    1: (),
    2: (tuple(_COL),),
    3: (
        tuple((i, 5) for i in range(1, 5)),
        tuple((5, j) for j in range(1, 5)),
        tuple((5, j) for j in range(6, 10)),
    ),
    4: (
        tuple((i, 5) for i in range(1, 5)),
        tuple((i, 5) for i in range(6, 10)),
        tuple((5, j) for j in range(1, 5)),
        tuple((5, j) for j in range(6, 10)),
    ),
}
# Random objects per room before the goal and keys are subtracted (num_objects = 4).
BASE_OBJECT_COUNTS: dict[int, tuple[int, ...]] = {1: (4,), 2: (2, 2), 3: (1, 1, 2), 4: (1, 1, 1, 1)}


def _room_map(n_rooms: int) -> np.ndarray:
    """(x, y) -> room index for interior cells, -1 for walls and door slots."""
    x, y = np.meshgrid(np.arange(GRID_SIZE), np.arange(GRID_SIZE), indexing="ij")
    interior = (x >= 1) & (x <= 9) & (y >= 1) & (y <= 9)
    left, upper = x < 5, y < 5
    if n_rooms == 1:
        room = np.zeros_like(x)
    elif n_rooms == 2:
        room = np.where(left, 0, 1)
        interior &= x != 5
    elif n_rooms == 3:
        room = np.where(left, np.where(upper, 0, 1), 2)
        interior &= (x != 5) & ~(left & (y == 5))
    else:
        room = np.where(left, np.where(upper, 0, 1), np.where(upper, 2, 3))
        interior &= (x != 5) & (y != 5)
    return np.where(interior, room, -1).astype(np.int32)


ROOM_MAPS: dict[int, np.ndarray] = {n: _room_map(n) for n in (1, 2, 3, 4)}


def room_of(n_rooms: int, x: int, y: int) -> int:
    """Room index of an interior cell (or -1)."""
    return int(ROOM_MAPS[n_rooms][x, y])
