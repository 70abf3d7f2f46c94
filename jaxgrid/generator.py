"""Layout generation for 1-4 rooms on 11x11 (SPEC Part B 1.5 with the Part A1 fixes).

One jittable function draws walls and doors, the goal, the agent, the keys for locked
doors (placed so every room is reachable, hidden in a same-colour box with some
probability), the random objects per room, optional locked decoy doors, and the
subtask. Placements are uniform over the allowed cells. A drawn layout is rejected
(and redrawn inside a `while_loop`) when some room's free cells are not connected or
an object cannot be reached: that keeps every scene solvable while staying uniform
over the solvable ones. Rejections are rare (a few per cent), so the loop costs little;
training does not call this per step anyway (see `wrappers.LayoutPool`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid.constants import (
    BASE_OBJECT_COUNTS,
    BOX,
    DOOR,
    DOOR_CANDIDATES,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    DOOR_ROOMS,
    EMPTY,
    GOAL,
    GREEN,
    GREY,
    GRID_SIZE,
    KEY,
    MAX_DOORS,
    MAX_ROOMS,
    NUM_COLOURS,
    NUM_POOL,
    POOL_TYPES,
    ROOM_MAPS,
    WALL,
)
from jaxgrid.missions import KIND_NAMES, KIND_TARGET_TYPES, MISSION_LOOKUP, GOTO_GOAL
from jaxgrid.params import EnvParams
from jaxgrid.state import MAX_LISTED, EnvState

MAX_TRIES = 64  # rejection-sampling cap; the acceptance rate is ~97%, so this is never reached in practice
N_CELLS = GRID_SIZE * GRID_SIZE
MAX_RANDOM_OBJECTS = 4
KEY_SLOTS = 2 * MAX_DOORS  # a door key (or its box) and the hidden key, per door
GOAL_SLOT = KEY_SLOTS
RANDOM_SLOT = KEY_SLOTS + 1
N_CELL_PICKS = 2 + MAX_DOORS + MAX_RANDOM_OBJECTS + MAX_ROOMS  # goal, agent, keys, random objects, decoys
N_UNIFORMS = 2 + NUM_COLOURS + 4 * MAX_DOORS + 1 + MAX_ROOMS  # room count, colours, doors, direction, decoys, kind
assert RANDOM_SLOT + MAX_RANDOM_OBJECTS <= MAX_LISTED


def _tables():
    """Per-room-count geometry as padded arrays, indexed by n_rooms - 1."""
    room_map = np.stack([ROOM_MAPS[n] for n in (1, 2, 3, 4)])
    n_doors = np.array([len(DOOR_ROOMS[n]) for n in (1, 2, 3, 4)], np.int32)
    cand = np.zeros((4, MAX_DOORS, 9, 2), np.int32)
    n_cand = np.ones((4, MAX_DOORS), np.int32)
    door_rooms = np.full((4, MAX_DOORS, 2), -1, np.int32)
    key_room = np.full((4, MAX_ROOMS, MAX_DOORS), -1, np.int32)
    base_counts = np.zeros((4, MAX_ROOMS), np.int32)
    for n in (1, 2, 3, 4):
        base_counts[n - 1, :n] = BASE_OBJECT_COUNTS[n]
        pairs = DOOR_ROOMS[n]
        for d, cells in enumerate(DOOR_CANDIDATES[n]):
            cand[n - 1, d, : len(cells)] = cells
            n_cand[n - 1, d] = len(cells)
            door_rooms[n - 1, d] = pairs[d]
        for agent in range(n):
            near = {r for pair in pairs if agent in pair for r in pair}  # rooms one door away (and itself)
            for d, (a, b) in enumerate(pairs):
                if agent in (a, b):
                    key_room[n - 1, agent, d] = agent  # a door of the agent's room: key at hand
                elif n == 4:
                    key_room[n - 1, agent, d] = a if a in near else b  # far door: key next door
                # 3 rooms: the far door never needs a key
    return room_map, n_doors, cand, n_cand, door_rooms, key_room, base_counts


ROOM_MAP_T, N_DOORS_T, DOOR_CAND_T, N_CAND_T, DOOR_ROOMS_T, KEY_ROOM_T, BASE_COUNTS_T = _tables()
POOL_TYPE_T = np.repeat(np.array(POOL_TYPES, np.int32), NUM_COLOURS)  # pool index p = type_slot * 6 + colour
POOL_COLOUR_T = np.tile(np.arange(NUM_COLOURS, dtype=np.int32), len(POOL_TYPES))
WALL_CELL = np.array([WALL, GREY, 0], np.uint8)
EMPTY_CELL = np.array([EMPTY, 0, 0], np.uint8)


def _neighbours_any(mask: jax.Array) -> jax.Array:
    """Cells with at least one 4-neighbour in `mask` (outside the grid counts as False)."""
    p = jnp.pad(mask, 1)
    return p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]


def _pick_cell(gumbel: jax.Array, mask: jax.Array):
    """A uniform cell of `mask` as (x, y) (Gumbel-max over a row of noise), and whether there was one."""
    flat = jnp.argmax(jnp.where(mask.reshape(-1), gumbel, -jnp.inf))
    return jnp.stack([flat // GRID_SIZE, flat % GRID_SIZE]).astype(jnp.int32), mask.any()


def _index(u: jax.Array, n) -> jax.Array:
    """A uniform integer in [0, n) from a uniform float in [0, 1)."""
    return jnp.minimum((u * n).astype(jnp.int32), jnp.asarray(n, jnp.int32) - 1)


def _put(grid, pos, cell, when):
    old = grid[pos[0], pos[1]]
    return grid.at[pos[0], pos[1]].set(jnp.where(when, cell, old))


def _rooms_connected(grid: jax.Array, n_rooms: jax.Array) -> jax.Array:
    """Each room's free cells form one 4-connected region and every object touches one.

    Min-label propagation over free cells (doors and objects block), so the number of
    labels that remain their own minimum is the number of free regions.
    """
    free = grid[..., 0] == EMPTY
    ids = jnp.arange(N_CELLS, dtype=jnp.int32).reshape(GRID_SIZE, GRID_SIZE)
    big = jnp.int32(N_CELLS)
    labels = jnp.where(free, ids, big)

    def sweep(labels):
        p = jnp.pad(labels, 1, constant_values=N_CELLS)
        best = jnp.minimum(jnp.minimum(p[:-2, 1:-1], p[2:, 1:-1]), jnp.minimum(p[1:-1, :-2], p[1:-1, 2:]))
        return jnp.where(free, jnp.minimum(labels, best), big)

    def cond(carry):
        return carry[1]

    def body(carry):
        labels, _ = carry
        new = sweep(labels)
        return new, jnp.any(new != labels)

    labels, _ = jax.lax.while_loop(cond, body, (labels, jnp.bool_(True)))
    regions = jnp.sum(free & (labels == ids))
    objects = (grid[..., 0] > EMPTY) & (grid[..., 0] != WALL)
    stranded = objects & ~_neighbours_any(free)
    return (regions == n_rooms) & ~stranded.any()


def _sample_layout(key: jax.Array, params: EnvParams):
    """One candidate layout and whether it is acceptable.

    All randomness is drawn up front in two calls (one Gumbel row per cell placement,
    one vector of uniforms for the scalar choices), and each run of placements of one
    kind (doors, keys, random objects, decoys) is a `lax.scan` over its slots: that
    keeps the program small, which matters because every PPO run and test compiles it.
    """
    k_cells, k_misc = jax.random.split(key)
    cell_noise = jax.random.gumbel(k_cells, (N_CELL_PICKS + 2, N_CELLS))
    uniforms = jax.random.uniform(k_misc, (N_UNIFORMS,))
    used = {"rows": 0, "uniforms": 0}  # how much of each draw the placements so far have taken

    def take(name: str, values: jax.Array, count: int) -> jax.Array:
        first = used[name]
        used[name] += count
        assert used[name] <= values.shape[0], f"more {name} taken than drawn: raise N_CELL_PICKS or N_UNIFORMS"
        return values[first:first + count]

    def noise_rows(count=None):
        """The next Gumbel row (or the next `count` rows)."""
        rows = take("rows", cell_noise, count or 1)
        return rows[0] if count is None else rows

    def u(shape=()):
        """The next uniforms, as `shape`."""
        return take("uniforms", uniforms, int(np.prod(shape))).reshape(shape)

    room_counts = jnp.array(params.room_counts, jnp.int32)
    n_rooms = room_counts[_index(u(), len(params.room_counts))]
    t = n_rooms - 1
    room_map = jnp.asarray(ROOM_MAP_T)[t]
    n_doors = jnp.asarray(N_DOORS_T)[t]
    grid = jnp.where((room_map < 0)[..., None], WALL_CELL, EMPTY_CELL)
    ok = jnp.bool_(True)

    # --- Between-room doors: distinct colours, lock state by parameter. ---
    colours = jnp.argsort(u((NUM_COLOURS,))).astype(jnp.int32)  # a uniform permutation
    door_valid = jnp.arange(MAX_DOORS) < n_doors
    slot = _index(u((MAX_DOORS,)), jnp.asarray(N_CAND_T)[t])
    door_pos = jnp.asarray(DOOR_CAND_T)[t, jnp.arange(MAX_DOORS), slot]
    if params.all_doors_open:
        locked = jnp.zeros(MAX_DOORS, bool)
        is_open = u((MAX_DOORS,)) < params.p_open
    else:
        locked = (u((MAX_DOORS,)) < params.p_locked) & door_valid
        is_open = jnp.zeros(MAX_DOORS, bool)
    key_in_box = u((MAX_DOORS,)) < params.p_key_in_box
    door_state = jnp.where(locked, DOOR_LOCKED, jnp.where(is_open, DOOR_OPEN, DOOR_CLOSED))

    def place_door(grid, door):
        pos, colour, state, valid = door
        return _put(grid, pos, jnp.stack([DOOR, colour, state]).astype(jnp.uint8), valid), None

    grid, _ = jax.lax.scan(place_door, grid, (door_pos, colours[:MAX_DOORS], door_state, door_valid))
    near_door = _neighbours_any(grid[..., 0] == DOOR)

    # --- Goal: anywhere free, not next to a door. ---
    goal_pos, has = _pick_cell(noise_rows(), (grid[..., 0] == EMPTY) & ~near_door)
    ok &= has
    grid = _put(grid, goal_pos, jnp.array([GOAL, GREEN, 0], jnp.uint8), True)
    goal_room = room_map[goal_pos[0], goal_pos[1]]

    # --- Agent: anywhere free, random direction (no door rule, as MiniGrid's place_agent). ---
    agent_pos, has = _pick_cell(noise_rows(), grid[..., 0] == EMPTY)
    ok &= has
    agent_dir = _index(u(), 4)
    agent_room = room_map[agent_pos[0], agent_pos[1]]
    agent_cell = jnp.zeros((GRID_SIZE, GRID_SIZE), bool).at[agent_pos[0], agent_pos[1]].set(True)

    def placeable(grid, room):
        return (grid[..., 0] == EMPTY) & ~near_door & ~agent_cell & (room_map == room)

    # --- Keys for locked doors, highest door index first (the original's order). ---
    def place_key(carry, slot):
        grid, box_contents, listed, keys_in_room, ok = carry
        i, noise = slot
        d = MAX_DOORS - 1 - i
        room = jnp.asarray(KEY_ROOM_T)[t, jnp.maximum(agent_room, 0), d]
        need = locked[d] & (room >= 0)
        pos, has = _pick_cell(noise, placeable(grid, room))
        ok &= has | ~need
        colour, boxed = colours[d], key_in_box[d]
        cell = jnp.stack([jnp.where(boxed, BOX, KEY), colour, 0]).astype(jnp.uint8)
        grid = _put(grid, pos, cell, need)
        box_contents = box_contents.at[pos[0], pos[1]].set(
            jnp.where(need & boxed, KEY, box_contents[pos[0], pos[1]]).astype(jnp.uint8)
        )
        listed = listed.at[2 * i].set(jnp.where(need, cell[:2], 0))
        listed = listed.at[2 * i + 1].set(jnp.where(need & boxed, jnp.stack([KEY, colour]).astype(jnp.uint8), 0))
        keys_in_room = keys_in_room.at[jnp.maximum(room, 0)].add(need.astype(jnp.int32))
        return (grid, box_contents, listed, keys_in_room, ok), None

    key_carry = (grid, jnp.zeros((GRID_SIZE, GRID_SIZE), jnp.uint8), jnp.zeros((MAX_LISTED, 2), jnp.uint8),
                 jnp.zeros(MAX_ROOMS, jnp.int32), ok)  # fmt: skip
    key_slots = (jnp.arange(MAX_DOORS), noise_rows(MAX_DOORS))
    (grid, box_contents, listed, keys_in_room, ok), _ = jax.lax.scan(place_key, key_carry, key_slots)
    listed_hidden = jnp.zeros(MAX_LISTED, bool).at[1:KEY_SLOTS:2].set(True)  # each door's hidden-key slot
    listed = listed.at[GOAL_SLOT].set(jnp.array([GOAL, GREEN], jnp.uint8))

    # --- Random objects: unique (type, colour) from the pool, room by room. ---
    rooms = jnp.arange(MAX_ROOMS)
    counts = jnp.asarray(BASE_COUNTS_T)[t] - (rooms == goal_room) - keys_in_room
    counts = jnp.where(rooms < n_rooms, jnp.maximum(counts, 0), 0)  # fixes the original's shared counter
    cum = jnp.cumsum(counts)
    locked_colour = jnp.zeros(NUM_COLOURS, bool).at[colours[:MAX_DOORS]].max(locked)
    boxed_colour = jnp.zeros(NUM_COLOURS, bool).at[colours[:MAX_DOORS]].max(locked & key_in_box)
    pool_colour = jnp.asarray(POOL_COLOUR_T)
    removed = ((jnp.asarray(POOL_TYPE_T) == KEY) & locked_colour[pool_colour]) | (
        (jnp.asarray(POOL_TYPE_T) == BOX) & boxed_colour[pool_colour]
    )
    scores = noise_rows()[:NUM_POOL] + jnp.where(removed, -jnp.inf, 0.0)
    _, drawn = jax.lax.top_k(scores, MAX_RANDOM_OBJECTS)

    def place_object(carry, slot):
        grid, listed, ok = carry
        s, noise, pool_index = slot
        active = s < cum[-1]
        pos, has = _pick_cell(noise, placeable(grid, jnp.sum(cum <= s)))
        ok &= has | ~active
        cell = jnp.stack([jnp.asarray(POOL_TYPE_T)[pool_index], jnp.asarray(POOL_COLOUR_T)[pool_index], 0])
        cell = cell.astype(jnp.uint8)
        grid = _put(grid, pos, cell, active)
        listed = listed.at[RANDOM_SLOT + s].set(jnp.where(active, cell[:2], 0))
        return (grid, listed, ok), None

    object_slots = (jnp.arange(MAX_RANDOM_OBJECTS), noise_rows(MAX_RANDOM_OBJECTS), drawn)
    (grid, listed, ok), _ = jax.lax.scan(place_object, (grid, listed, ok), object_slots)

    # --- Locked decoy doors inside rooms, in colours no between-room door uses. ---
    if params.decoy_doors:
        n_decoys = jnp.minimum(n_rooms, NUM_COLOURS - n_doors)
        room_order = jnp.argsort(-(u((MAX_ROOMS,)) + (rooms < n_rooms)))

        def place_decoy(carry, slot):
            grid, ok = carry
            j, noise, room = slot
            active = j < n_decoys
            pos, has = _pick_cell(noise, placeable(grid, room))
            ok &= has | ~active
            colour = colours[jnp.minimum(n_doors + j, NUM_COLOURS - 1)]
            grid = _put(grid, pos, jnp.stack([DOOR, colour, DOOR_LOCKED]).astype(jnp.uint8), active)
            return (grid, ok), None

        decoy_slots = (jnp.arange(MAX_ROOMS), noise_rows(MAX_ROOMS), room_order)
        (grid, ok), _ = jax.lax.scan(place_decoy, (grid, ok), decoy_slots)

    # --- Subtask: a uniform kind, then a uniform eligible target of that kind. ---
    kind_ids = jnp.array([KIND_NAMES.index(s) for s in params.subtasks], jnp.int32)
    kind = kind_ids[_index(u(), len(kind_ids))]
    cand_type = jnp.concatenate([jnp.full(MAX_DOORS, DOOR, jnp.int32), listed[:, 0].astype(jnp.int32)])
    cand_colour = jnp.concatenate([colours[:MAX_DOORS], listed[:, 1].astype(jnp.int32)])
    present = jnp.concatenate([door_valid, (listed[:, 0] > 0) & ~listed_hidden])
    unlocked = jnp.concatenate([~locked, jnp.ones(MAX_LISTED, bool)])
    eligible_by_kind = []
    for k in range(3):
        allowed = jnp.isin(cand_type, jnp.array(KIND_TARGET_TYPES[k]))
        eligible_by_kind.append(present & allowed & (unlocked | (k != 1)))  # no keyless toggle of locked doors
    eligible = jnp.stack(eligible_by_kind + [jnp.zeros_like(present)])[kind]
    target = jnp.argmax(jnp.where(eligible, noise_rows()[: eligible.shape[0]], -jnp.inf))
    lookup = jnp.asarray(MISSION_LOOKUP)
    mission = jnp.where(
        kind == GOTO_GOAL, lookup[GOTO_GOAL, GOAL, 0], lookup[kind, cand_type[target], cand_colour[target]]
    )
    ok &= (kind == GOTO_GOAL) | eligible.any()
    ok &= _rooms_connected(grid, n_rooms)

    state = EnvState(
        grid=grid,
        box_contents=box_contents,
        agent_pos=agent_pos,
        agent_dir=agent_dir.astype(jnp.int32),
        carrying=jnp.zeros(3, jnp.uint8),
        step_count=jnp.int32(0),
        mission_id=mission.astype(jnp.int32),
        toggled_target=jnp.bool_(False),
        n_rooms=n_rooms.astype(jnp.int32),
        door_pos=jnp.where(door_valid[:, None], door_pos, 0).astype(jnp.int32),
        listed=listed,
    )
    return state, ok


@functools.lru_cache(maxsize=None)
def _layout_shapes(params: EnvParams):
    """The shapes of `_sample_layout`'s (state, ok), traced once per params (they do not depend on the key), so
    that each trace of `generate` traces the sampler once, in the loop's body, instead of twice."""
    return jax.eval_shape(_sample_layout, jax.random.key(0), params)


def generate(key: jax.Array, params: EnvParams) -> EnvState:
    """A fresh solvable layout (jittable; vmap it for many).

    Draws candidates until one is acceptable; the loop starts from a placeholder marked
    unacceptable, so the sampler appears once in the compiled program.
    """
    placeholder = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), _layout_shapes(params))

    def cond(carry):
        _, _, ok, tries = carry
        return ~ok & (tries < MAX_TRIES)

    def body(carry):
        key, _, _, tries = carry
        key, sub = jax.random.split(key)
        state, ok = _sample_layout(sub, params)
        return key, state, ok, tries + 1

    _, state, _, _ = jax.lax.while_loop(cond, body, (key, placeholder[0], placeholder[1], jnp.int32(0)))
    return state
