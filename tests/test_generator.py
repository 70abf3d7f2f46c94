"""Property tests of the layout generator (SPEC Part B 1.5 with the A1 fixes), checked in plain Python."""

from __future__ import annotations

import hashlib
from collections import deque

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jaxgrid_layouts import CHUNK, generated, take

import jaxgrid
from jaxgrid.constants import (
    BASE_OBJECT_COUNTS,
    BOX,
    DOOR,
    DOOR_LOCKED,
    DOOR_ROOMS,
    EMPTY,
    GOAL,
    KEY,
    ROOM_MAPS,
    WALL,
)
from jaxgrid.missions import GOTO_GOAL, KIND_NAMES, MISSION_KIND, MISSION_TARGET_COLOUR, MISSION_TARGET_TYPE, TOGGLE

CONFIGS = {
    "subtasks": jaxgrid.EnvParams(room_counts=(1, 2, 3, 4)),
    "complex": jaxgrid.params_for_task("complex"),
    "complex-decoys": jaxgrid.params_for_task("complex", decoy_doors=True, room_counts=(3, 4), p_key_in_box=1.0),
}
BATCH = CHUNK


def _generated(config: str, seed: int, n: int = BATCH):
    return generated(CONFIGS[config], seed, n)


def _layouts(config: str, seed: int):
    states = _generated(config, seed)
    return [take(states, i) for i in range(BATCH)]


def _neighbours(x, y):
    return ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1))


def _between_room_doors(state):
    n_doors = len(DOOR_ROOMS[int(state.n_rooms)])
    return [tuple(int(v) for v in state.door_pos[d]) for d in range(n_doors)]


def _solvable(state) -> bool:
    """Reach the subtask's target (or the goal) walking over free cells and unlocked doors,
    unlocking a locked door once its key (or the box hiding it) has been reached.
    Objects are never moved, so this under-approximates what the agent can do."""
    grid = state.grid
    kind = int(MISSION_KIND[state.mission_id])
    target = (int(MISSION_TARGET_TYPE[state.mission_id]), int(MISSION_TARGET_COLOUR[state.mission_id]))
    unlocked_colours: set[int] = set()
    while True:
        start = tuple(int(v) for v in state.agent_pos)
        seen, queue, touched = {start}, deque([start]), set()
        while queue:
            x, y = queue.popleft()
            for nx, ny in _neighbours(x, y):
                t, c, s = (int(v) for v in grid[nx, ny])
                touched.add((nx, ny))
                passable = t == EMPTY or (t == DOOR and (s != DOOR_LOCKED or c in unlocked_colours))
                if kind == GOTO_GOAL and t == GOAL:
                    return True
                if passable and (nx, ny) not in seen:
                    seen.add((nx, ny))
                    queue.append((nx, ny))
        touched_objects = {(int(grid[c][0]), int(grid[c][1])) for c in touched}
        if kind != GOTO_GOAL and target in touched_objects:
            if kind != TOGGLE or target[0] != DOOR:
                return True
        keys = {c for (t, c) in touched_objects if t == KEY} | {
            int(grid[cell][1]) for cell in touched if grid[cell][0] == BOX and state.box_contents[cell] == KEY
        }
        new = keys - unlocked_colours
        if not new:
            return kind == TOGGLE and target in touched_objects
        unlocked_colours |= new


@pytest.mark.slow  # 25 x 48 layouts checked in Python
@settings(max_examples=25, deadline=None)
@given(config=st.sampled_from(sorted(CONFIGS)), seed=st.integers(0, 2**31 - 1))
def test_generated_layouts_satisfy_the_placement_rules(config, seed):
    params = CONFIGS[config]
    for state in _layouts(config, seed):
        grid, n = state.grid, int(state.n_rooms)
        room_map = ROOM_MAPS[n]
        assert n in params.room_counts
        # Outer wall ring and the room walls are intact.
        assert (grid[room_map < 0][:, 0] != EMPTY).all()
        assert ((grid[..., 0] == WALL) | (room_map >= 0) | (grid[..., 0] == DOOR)).all()
        # Each (type, colour) at most once; exactly one goal; the agent on a free cell.
        objects = [(int(t), int(c)) for t, c, _ in grid.reshape(-1, 3) if t not in (EMPTY, WALL)]
        assert len(objects) == len(set(objects))
        assert sum(t == GOAL for t, _ in objects) == 1
        ax, ay = (int(v) for v in state.agent_pos)
        assert grid[ax, ay, 0] == EMPTY and 0 <= int(state.agent_dir) < 4
        # Nothing (goal included) next to a between-room door; doors sit in their wall slots.
        doors = _between_room_doors(state)
        assert len(doors) == len(set(doors)) == len(DOOR_ROOMS[n])
        for x, y in doors:
            assert grid[x, y, 0] == DOOR and room_map[x, y] < 0
            for cell in _neighbours(x, y):
                assert grid[cell][0] in (EMPTY, WALL), f"object next to the door at {(x, y)}"
        if params.all_doors_open:
            assert all(grid[d][2] != DOOR_LOCKED for d in doors)
        # Decoy doors: locked, inside rooms, colours unused by the between-room doors.
        decoys = [(x, y) for x, y in zip(*np.nonzero(grid[..., 0] == DOOR)) if room_map[x, y] >= 0]
        expected_decoys = min(n, 6 - len(doors)) if params.decoy_doors else 0
        assert len(decoys) == expected_decoys
        assert all(grid[d][2] == DOOR_LOCKED for d in decoys)
        assert not {int(grid[d][1]) for d in decoys} & {int(grid[d][1]) for d in doors}
        # Random objects per room: the base count less the goal and keys there, never negative.
        keys_per_room, random_per_room = np.zeros(4, int), np.zeros(4, int)
        door_colours = {int(grid[d][1]): d for d in doors}
        for x, y in zip(*np.nonzero(np.isin(grid[..., 0], (KEY, BOX, 6)))):
            t, c = int(grid[x, y, 0]), int(grid[x, y, 1])
            is_door_key = c in door_colours and grid[door_colours[c]][2] == DOOR_LOCKED and (
                t == KEY or state.box_contents[x, y] == KEY)
            (keys_per_room if is_door_key else random_per_room)[room_map[x, y]] += 1
        goal_room = room_map[tuple(np.argwhere(grid[..., 0] == GOAL)[0])]
        for r, base in enumerate(BASE_OBJECT_COUNTS[n]):
            assert random_per_room[r] == max(base - (goal_room == r) - keys_per_room[r], 0)
        # The mission names an object that is present (visible), and the scene is solvable.
        kind = int(MISSION_KIND[state.mission_id])
        if kind != GOTO_GOAL:
            assert (int(MISSION_TARGET_TYPE[state.mission_id]), int(MISSION_TARGET_COLOUR[state.mission_id])) in objects
        assert _solvable(state), jaxgrid.describe(state)


@pytest.mark.slow
def test_keys_for_locked_doors_are_where_the_original_puts_them():
    """2 rooms: in the agent's room; 3 rooms: the two doors of the agent's room have keys there and the far
    door none; 4 rooms: far-door keys in the neighbouring room that borders that door."""
    states = _generated("complex", 11, 400)
    checked = 0
    for i in range(400):
        s = take(states, i)
        n, grid = int(s.n_rooms), s.grid
        room_map, pairs = ROOM_MAPS[n], DOOR_ROOMS[n]
        agent_room = room_map[tuple(s.agent_pos)]
        for (a, b), cell in zip(pairs, _between_room_doors(s)):
            if grid[cell][2] != DOOR_LOCKED:
                continue
            colour = int(grid[cell][1])
            where = [(x, y) for x, y in zip(*np.nonzero(grid[..., 1] == colour))
                     if grid[x, y, 0] == KEY or (grid[x, y, 0] == BOX and s.box_contents[x, y] == KEY)]
            if agent_room in (a, b):
                assert len(where) == 1 and room_map[where[0]] == agent_room
            elif n == 3:
                assert where == []
            else:
                assert len(where) == 1 and room_map[where[0]] in (a, b)
                key_room = room_map[where[0]]
                assert any(agent_room in p and key_room in p for p in pairs)
            checked += 1
    assert checked > 200


@pytest.mark.slow
def test_distributions_match_the_original():
    """Room counts, door locks, boxed keys and subtask kinds are drawn as the original draws them."""
    n = 2000
    complex_states = _generated("complex", 1, n)
    rooms = np.bincount(complex_states.n_rooms, minlength=5)[2:] / n
    assert np.all(np.abs(rooms - 1 / 3) < 0.05)
    door_cells = complex_states.grid[np.arange(n)[:, None], complex_states.door_pos[:, :, 0], complex_states.door_pos[:, :, 1]]
    valid = np.arange(4)[None] < np.array([0, 0, 1, 3, 4])[complex_states.n_rooms][:, None]
    locked = (door_cells[..., 2] == DOOR_LOCKED)[valid].mean()
    assert abs(locked - 0.5) < 0.05
    # A locked door's colour has no random key, so any key of that colour (loose or boxed) is the door's key.
    hidden = loose = 0
    for i in np.flatnonzero(valid.any(axis=1)):
        g, boxes = complex_states.grid[i], complex_states.box_contents[i]
        for colour in door_cells[i][valid[i] & (door_cells[i][:, 2] == DOOR_LOCKED)][:, 1]:
            loose += int(((g[..., 0] == KEY) & (g[..., 1] == colour)).sum())
            hidden += int(((g[..., 0] == BOX) & (g[..., 1] == colour) & (boxes == KEY)).sum())
    boxed = hidden / (hidden + loose)
    assert abs(boxed - 0.5) < 0.06
    all_states = _generated("subtasks", 2, n)  # the training params over every room count
    kinds = np.bincount(MISSION_KIND[all_states.mission_id], minlength=4) / n
    assert np.all(np.abs(kinds - 0.25) < 0.04)
    # a kind listed twice is drawn twice as often (PPO's --subtasks weights task all's mix this way)
    weighted = generated(jaxgrid.EnvParams(subtasks=("pickup", "pickup", "toggle")), 3, 960)
    kinds = np.bincount(MISSION_KIND[weighted.mission_id], minlength=4) / 960
    pickup, toggle = KIND_NAMES.index("pickup"), KIND_NAMES.index("toggle")
    assert abs(kinds[pickup] - 2 / 3) < 0.05 and abs(kinds[toggle] - 1 / 3) < 0.05


# The layouts a seed draws are part of every committed number (the eval episodes are generated from fixed keys), so a
# change to the generator must keep them bit for bit. Pinned: the first 16 hex digits of the sha256 of every field of
# 48 layouts from seed 20261224, as drawn at 75f3cba and after the generator's placements became scans (42cbe1f).
PINNED_DIGESTS = {"complex": "69665fb31b66cebb", "complex-decoys": "44b3c7603bfc01fa", "subtasks": "7b08be685d825c56"}


@pytest.mark.slow  # one generator compile per config
@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_a_seed_draws_the_pinned_layouts(config):
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(_generated(config, 20261224)):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    assert digest.hexdigest()[:16] == PINNED_DIGESTS[config], "the generator draws other layouts than it did"
