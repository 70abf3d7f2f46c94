"""The explicit state pytree of one world, and the observation pytree."""

from __future__ import annotations

import jax
from flax import struct

MAX_LISTED = 13  # per door: its key (or box) and the hidden key; the goal; up to 4 random objects


@struct.dataclass
class EnvState:
    """Everything `step` needs, and what `describe` reads.

    grid: (11, 11, 3) uint8, indexed [x, y], in MiniGrid's (type, colour, state) encoding;
        empty cells are (1, 0, 0). The agent is not drawn in the grid.
    box_contents: (11, 11) uint8 object type hidden in the box at that cell (0 = none);
        the hidden object has the box's colour.
    carrying: (3,) uint8 (type, colour, contents-type) of the held object, type 0 = none.
    toggled_target: the current toggle subtask's target has changed state (effect-based).
    n_rooms, door_pos (4, 2) and listed (MAX_LISTED, 2) (type, colour in placement order,
        type 0 = unused slot) describe the layout for the scene text.
    """

    grid: jax.Array
    box_contents: jax.Array
    agent_pos: jax.Array  # (2,) int32, (x, y)
    agent_dir: jax.Array  # () int32, 0 = +x, 1 = +y, 2 = -x, 3 = -y
    carrying: jax.Array
    step_count: jax.Array  # () int32
    mission_id: jax.Array  # () int32, index into jaxgrid.MISSIONS
    toggled_target: jax.Array  # () bool
    n_rooms: jax.Array  # () int32
    door_pos: jax.Array
    listed: jax.Array


@struct.dataclass
class Observation:
    """One frame: image (7, 7, 3) uint8 [x, y, channel], direction () int32, mission tokens
    (32,) int32 and mission_id () int32. The frame-stack wrapper stacks image to
    (4, 7, 7, 3) and turns direction into one-hot rows (4, 4) uint8 (zero rows = padding)."""

    image: jax.Array
    direction: jax.Array
    mission: jax.Array
    mission_id: jax.Array
