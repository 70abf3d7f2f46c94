"""The 7x7 egocentric view in MiniGrid's exact encoding and layout.

MiniGrid slices the grid in front of the agent and rotates it so the agent sits at view
cell (3, 6) facing up. That is a fixed map from view cell to world offset per
direction, so the view is one gather of 49 cells (`VIEW_OFFSETS` is derived below by
replaying MiniGrid's slice-and-rotate on coordinates, not written by hand).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid.constants import DOOR, DOOR_OPEN, EMPTY, GOAL, GREY, GRID_SIZE, VIEW_SIZE, WALL
from jaxgrid.missions import MISSION_TARGET_COLOUR, MISSION_TARGET_TYPE, MISSION_TOKENS
from jaxgrid.state import EnvState, Observation

AGENT_VIEW_X, AGENT_VIEW_Y = VIEW_SIZE // 2, VIEW_SIZE - 1


def _view_offsets() -> np.ndarray:
    """(4, 7, 7, 2): world offset from the agent of each view cell, per direction."""
    half = VIEW_SIZE // 2
    # MiniGrid get_view_exts: top-left corner of the slice, relative to the agent.
    top = {0: (0, -half), 1: (-half, 0), 2: (-VIEW_SIZE + 1, -half), 3: (-half, -VIEW_SIZE + 1)}
    out = np.zeros((4, VIEW_SIZE, VIEW_SIZE, 2), np.int32)
    for d in range(4):
        i, j = np.meshgrid(np.arange(VIEW_SIZE), np.arange(VIEW_SIZE), indexing="ij")
        view = np.stack([top[d][0] + i, top[d][1] + j], axis=-1)
        for _ in range(d + 1):  # Grid.rotate_left: new[j, H - 1 - i] = old[i, j]
            rotated = np.empty_like(view)
            rotated[:, ::-1] = np.transpose(view, (1, 0, 2))
            view = rotated
        out[d] = view
    return out


VIEW_OFFSETS = _view_offsets()
assert (VIEW_OFFSETS[:, AGENT_VIEW_X, AGENT_VIEW_Y] == 0).all()
WALL_CELL = np.array([WALL, GREY, 0], np.uint8)  # NumPy: no JAX backend start at import (jax.distributed needs that)


def _row_visibility_table() -> np.ndarray:
    """Lookup table for one row of MiniGrid's `process_vis`.

    `process_vis` sweeps the view row by row from the agent's row upwards: left to
    right, then right to left, each lit see-through cell lighting its side neighbour
    and the two cells above. A row's outcome depends only on which of its cells are
    lit on entry (7 bits) and which are see-through (7 bits), so the 2**14 cases are
    tabulated here by running that loop: entry = lit_on_entry | see_through << 7 ->
    row_visible | lit_above << 7.
    """
    table = np.zeros(1 << (2 * VIEW_SIZE), np.int32)
    for entry in range(table.size):
        m = [(entry >> i) & 1 for i in range(VIEW_SIZE)]
        t = [(entry >> (VIEW_SIZE + i)) & 1 for i in range(VIEW_SIZE)]
        up = [0] * VIEW_SIZE
        for i in range(VIEW_SIZE - 1):
            if m[i] and t[i]:
                m[i + 1] = up[i + 1] = up[i] = 1
        for i in reversed(range(1, VIEW_SIZE)):
            if m[i] and t[i]:
                m[i - 1] = up[i - 1] = up[i] = 1
        table[entry] = sum(b << i for i, b in enumerate(m)) | sum(b << i for i, b in enumerate(up)) << VIEW_SIZE
    return table


ROW_VISIBILITY = _row_visibility_table()
_BITS = 1 << np.arange(VIEW_SIZE, dtype=np.int32)


def visible_mask(transparent: jax.Array) -> jax.Array:
    """MiniGrid's `process_vis` on a (7, 7) [x, y] see-behind mask: seven table lookups,
    one per row from the agent's row (y = 6) up."""
    rows = jnp.sum(transparent.astype(jnp.int32) * jnp.asarray(_BITS)[:, None], axis=0)  # (7,) bits over x
    table = jnp.asarray(ROW_VISIBILITY)
    lit = jnp.int32(1 << AGENT_VIEW_X)
    visible_rows = [None] * VIEW_SIZE
    for j in reversed(range(VIEW_SIZE)):
        entry = table[lit | (rows[j] << VIEW_SIZE)]
        visible_rows[j] = entry & ((1 << VIEW_SIZE) - 1)
        lit = entry >> VIEW_SIZE
    visible_rows = jnp.stack(visible_rows)  # (7,) over y
    return (visible_rows[None, :] & jnp.asarray(_BITS)[:, None]) != 0


def _view_coords(state: EnvState):
    """(xs, ys, inside): the world coordinates of the 49 view cells (7, 7) each, clipped into the grid, and
    whether each lies inside it."""
    offsets = jnp.asarray(VIEW_OFFSETS)[state.agent_dir]
    xs = state.agent_pos[0] + offsets[..., 0]
    ys = state.agent_pos[1] + offsets[..., 1]
    inside = (xs >= 0) & (xs < GRID_SIZE) & (ys >= 0) & (ys < GRID_SIZE)
    return jnp.clip(xs, 0, GRID_SIZE - 1), jnp.clip(ys, 0, GRID_SIZE - 1), inside


def view_cells(state: EnvState) -> jax.Array:
    """(7, 7, 3) grid cells under the view, out-of-grid cells as walls (before occlusion)."""
    xs, ys, inside = _view_coords(state)
    return jnp.where(inside[..., None], state.grid[xs, ys], WALL_CELL)


def _unoccluded(cells: jax.Array) -> jax.Array:
    """(7, 7) bool: the view cells that walls and closed doors leave visible (MiniGrid's occlusion)."""
    kind = cells[..., 0]
    return visible_mask(~((kind == WALL) | ((kind == DOOR) & (cells[..., 2] != DOOR_OPEN))))


def visible_cells(state: EnvState, see_through_walls: bool = True) -> jax.Array:
    """(11, 11) bool [x, y]: the grid cells this step's observation shows (the view square, less
    what walls and closed doors hide when `see_through_walls` is False)."""
    xs, ys, shown = _view_coords(state)
    if not see_through_walls:
        shown = shown & _unoccluded(view_cells(state))
    # out-of-grid view cells land on a clipped cell with False: `max` keeps any True there
    return jnp.zeros((GRID_SIZE, GRID_SIZE), bool).at[xs, ys].max(shown)


def egocentric_image(state: EnvState, see_through_walls: bool) -> jax.Array:
    """The agent's (7, 7, 3) uint8 view, exactly as MiniGrid's `gen_obs` encodes it."""
    cells = view_cells(state)
    if not see_through_walls:
        visible = _unoccluded(cells)
    carried = jnp.where(
        state.carrying[0] > 0,
        jnp.stack([state.carrying[0], state.carrying[1], jnp.uint8(0)]),
        jnp.array([EMPTY, 0, 0], jnp.uint8),
    )
    cells = cells.at[AGENT_VIEW_X, AGENT_VIEW_Y].set(carried)
    if not see_through_walls:
        cells = jnp.where(visible[..., None], cells, jnp.uint8(0))
    return cells


def observe(state: EnvState, see_through_walls: bool = True) -> Observation:
    return Observation(
        image=egocentric_image(state, see_through_walls),
        direction=state.agent_dir,
        mission=jnp.asarray(MISSION_TOKENS)[state.mission_id],
        mission_id=state.mission_id,
    )


def target_in_frames(image: jax.Array, mission_id: jax.Array) -> jax.Array:
    """(..., F, 7, 7, 3) encoded frames, (...,) mission ids -> (..., F) whether each frame shows the mission's
    target: its object (type and colour), or any goal cell for "go to goal"."""
    kind_type = jnp.asarray(MISSION_TARGET_TYPE)[mission_id][..., None, None, None]
    colour = jnp.asarray(MISSION_TARGET_COLOUR)[mission_id][..., None, None, None]
    hit = (image[..., 0] == kind_type) & ((image[..., 1] == colour) | (kind_type == GOAL))
    return hit.any(axis=(-2, -1))
