"""Oracle optimality (issue 24): on generated single-subtask layouts the BFS oracle's episode length equals
the shortest success an independent breadth-first search finds.

The search here is plain Python over the whole world state (agent cell and direction, the carried object,
every cell's (type, colour, door state, box contents), the toggle subtask's "took effect" flag), with the
step rules of jaxgrid/dynamics.py written out again, action by action, from SPEC A1; it calls neither
train/oracle.py nor the jitted step. It runs under two rule sets:

- `objects_stay=True`: the oracle's own model (train/oracle.py's docstring). Doors may be toggled at will,
  but keys, balls and boxes are never moved: the only pickup is the pickup subtask's target and the only box
  toggled is the toggle subtask's target. The oracle must match it exactly on every layout.
- `objects_stay=False`: every action the world allows, so a ball in the way may be picked up (and dropped
  elsewhere) and an empty box toggled away. This is the true optimum. The oracle does not reach it on a few
  per cent of layouts (see `test_oracle_is_shortest_with_every_action`, a strict xfail).

Layouts come from one batched reset of the `all` world, split by subtask kind: a kind's layouts are then
distributed as that kind's own task draws them (the generator draws the kind from its own uniform and accepts
a (layout, kind) pair by the same rule), and one compile of the generator and one of the rollout serve all
four tasks (the step does not read `EnvParams.subtasks`).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from jaxgrid_layouts import take

import jaxgrid
from jaxgrid.build import build_state
from jaxgrid.constants import (
    BALL,
    BOX,
    DIR_TO_VEC,
    DOOR,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    EMPTY,
    GOAL,
    GRID_SIZE,
    KEY,
)
from jaxgrid.missions import (
    GOTO_GOAL,
    GOTO_OBJECT,
    MISSION_KIND,
    MISSION_TARGET_COLOUR,
    MISSION_TARGET_TYPE,
    MISSIONS,
    PICKUP,
    TOGGLE,
)
from train.evaluate import eval_layouts, run_episodes
from train.executors import oracle_policy

TASKS = ("goto_goal", "goto_object", "pickup", "toggle")
KIND_OF_TASK = {"goto_goal": GOTO_GOAL, "goto_object": GOTO_OBJECT, "pickup": PICKUP, "toggle": TOGGLE}
PER_TASK = 256
CHUNK = 128  # oracle episodes per rollout batch
DRAWN = 1280  # layouts of the `all` world; each kind gets about 320, and the first PER_TASK of each are used
PARAMS = jaxgrid.params_for_task("all")
EMPTY_CELL = bytes((EMPTY, 0, 0, 0))


# --- the independent search ---------------------------------------------------------------------------------


def _cells(grid: np.ndarray, box_contents: np.ndarray) -> bytes:
    """The grid as bytes, 4 per cell in [x, y] order: (type, colour, door state, box contents)."""
    return np.concatenate([grid, box_contents[..., None]], axis=-1).astype(np.uint8).tobytes()


def _with(cells: bytes, i: int, cell: bytes) -> bytes:
    return cells[: 4 * i] + cell + cells[4 * i + 4 :]


def shortest_success(grid, box_contents, agent_pos, agent_dir, mission_id, objects_stay: bool, max_steps: int):
    """Fewest steps from this fresh layout to the step that pays the subtask's reward (None: not within
    `max_steps`). Training semantics: `done` ends the episode, stepping onto the goal ends it (paid only in
    "go to goal"), and a key that unlocks its door is used up."""
    kind = int(MISSION_KIND[mission_id])
    target = (int(MISSION_TARGET_TYPE[mission_id]), int(MISSION_TARGET_COLOUR[mission_id]))
    assert PARAMS.key_used_up and not PARAMS.hierarchical  # the rules below are these settings'
    nothing = (0, 0, 0)
    start = (int(agent_pos[0]), int(agent_pos[1]), int(agent_dir), nothing, False, _cells(grid, box_contents))
    seen, frontier = {start}, [start]
    for steps in range(1, max_steps + 1):  # every state in `frontier` is steps - 1 actions from the start
        later = []
        for x, y, d, carried, toggled, cells in frontier:
            fx, fy = x + int(DIR_TO_VEC[d][0]), y + int(DIR_TO_VEC[d][1])  # never outside: the outer ring is wall
            i = fx * GRID_SIZE + fy
            ftype, fcolour, fstate, fcontents = cells[4 * i : 4 * i + 4]
            front_is_target = (ftype, fcolour) == target
            # done: pays if the subtask's condition holds now; otherwise it ends the episode unpaid
            if (
                (kind == GOTO_OBJECT and front_is_target)
                or (kind == TOGGLE and toggled)
                or (kind == PICKUP and carried[:2] == target)
            ):
                return steps
            successors = [(x, y, (d + 3) % 4, carried, toggled, cells), (x, y, (d + 1) % 4, carried, toggled, cells)]
            # forward: into empty cells, open doors and the goal (which ends the episode)
            if ftype == GOAL:
                if kind == GOTO_GOAL:
                    return steps
            elif ftype == EMPTY or (ftype == DOOR and fstate == DOOR_OPEN):
                successors.append((fx, fy, d, carried, toggled, cells))
            # pickup: a key, ball or box (with what it holds), with empty hands
            may_move = not objects_stay or (kind == PICKUP and front_is_target)
            if ftype in (KEY, BALL, BOX) and carried == nothing and may_move:
                successors.append((x, y, d, (ftype, fcolour, fcontents), toggled, _with(cells, i, EMPTY_CELL)))
            # drop: onto an empty cell (a box keeps its contents)
            if ftype == EMPTY and carried != nothing and not objects_stay:
                dropped = bytes((carried[0], carried[1], 0, carried[2]))
                successors.append((x, y, d, nothing, toggled, _with(cells, i, dropped)))
            # toggle: unlock with the door's key (used up), flip an unlocked door, open a box into its contents
            changed, holding = None, carried
            if ftype == DOOR and fstate == DOOR_LOCKED:
                if carried[:2] == (KEY, fcolour):
                    changed, holding = bytes((DOOR, fcolour, DOOR_OPEN, 0)), nothing
            elif ftype == DOOR:
                changed = bytes((DOOR, fcolour, DOOR_CLOSED if fstate == DOOR_OPEN else DOOR_OPEN, 0))
            elif ftype == BOX and (not objects_stay or (kind == TOGGLE and front_is_target)):
                changed = bytes((fcontents, fcolour, 0, 0)) if fcontents else EMPTY_CELL
            if changed is not None:
                took_effect = toggled or (kind == TOGGLE and front_is_target)
                successors.append((x, y, d, holding, took_effect, _with(cells, i, changed)))
            for s in successors:
                if s not in seen:
                    seen.add(s)
                    later.append(s)
        frontier = later
        if not frontier:
            return None
    return None


def test_search_on_hand_built_states():
    """The search's answers on states counted by hand (the first two as in test_ppo_oracle.py); in the
    last a box stands between the agent and the ball: walking round it takes 7 steps, and toggling the
    (empty) box away or picking it up, then stepping forward, takes 3."""
    cases = [
        (one_room("go to red ball", [("red ball", (5, 2)), ("goal", (8, 8))], ((2, 2), 0)), 3, 3),
        (one_room("pick up blue key", [("blue key", (2, 5)), ("goal", (8, 8))], ((2, 2), 0)), 5, 5),
        (one_room("toggle green box", [("green box", (2, 1)), ("goal", (8, 8))], ((2, 2), 0)), 3, 3),
        (one_room("go to goal", [("goal", (1, 4))], ((1, 1), 0)), 4, 4),  # right, forward x3 onto it
        (one_room("go to red ball", [("blue box", (2, 1)), ("red ball", (3, 1)), ("goal", (8, 8))], ((1, 1), 0)), 7, 3),
    ]
    for state, in_place, every_action in cases:
        s = jax.tree.map(np.asarray, state)
        args = (s.grid, s.box_contents, s.agent_pos, s.agent_dir, int(s.mission_id))
        got = [shortest_success(*args, objects_stay=stay, max_steps=PARAMS.max_steps) for stay in (True, False)]
        assert got == [in_place, every_action], (MISSIONS[int(s.mission_id)], got)


def one_room(mission, objects, agent):
    return build_state(n_rooms=1, objects=objects, agent=agent, mission=mission)


# --- the layouts and the oracle's episodes ------------------------------------------------------------------


def _bfs_lengths(states, objects_stay: bool) -> np.ndarray:
    """(E,) int: `shortest_success` of each layout of a batched numpy state, -1 where none."""
    lengths = []
    for j in range(len(states.mission_id)):
        s = take(states, j)
        args = (s.grid, s.box_contents, s.agent_pos, s.agent_dir, int(s.mission_id))
        lengths.append(shortest_success(*args, objects_stay=objects_stay, max_steps=PARAMS.max_steps))
    return np.array([-1 if n is None else n for n in lengths])


def _oracle_episodes(layouts, order: np.ndarray) -> dict:
    """The oracle's episode length and reward per layout (`run_episodes`), rolled out CHUNK layouts at a
    time in `order`: a batch's loop (and the oracle's distance sweeps in it) runs until its longest episode
    ends, so batches of similar lengths cost about half of one big batch. One shape, so one compile."""
    results = [
        run_episodes(oracle_policy, None, PARAMS, take(layouts, order[i : i + CHUNK]), jax.random.key(0))
        for i in range(0, len(order), CHUNK)
    ]
    out = {}
    for name in ("length", "reward"):
        out[name] = np.empty(len(order), results[0][name].dtype)
        out[name][order] = np.concatenate([r[name] for r in results])
    return out


@pytest.fixture(scope="module")
def episodes():
    """task -> its first PER_TASK layouts: `index` (among the DRAWN), `states` (numpy), `bfs` (the
    search's lengths with objects in place), the oracle's episode `length` and `reward`."""
    layouts = jax.tree.map(np.asarray, eval_layouts(PARAMS, jax.random.split(jax.random.key(24), DRAWN)))
    kinds = MISSION_KIND[layouts[0].mission_id]
    index = {}
    for task in TASKS:
        of_task = np.flatnonzero(kinds == KIND_OF_TASK[task])
        assert len(of_task) >= PER_TASK, f"{task}: only {len(of_task)} of {DRAWN} layouts"
        index[task] = of_task[:PER_TASK]
    layouts = take(layouts, np.concatenate([index[task] for task in TASKS]))
    bfs = _bfs_lengths(layouts[0], objects_stay=True)
    oracle = _oracle_episodes(layouts, np.argsort(bfs, kind="stable"))
    out = {}
    for t, task in enumerate(TASKS):
        rows = np.arange(t * PER_TASK, (t + 1) * PER_TASK)
        out[task] = {
            "index": index[task],
            "states": take(layouts[0], rows),
            "bfs": bfs[rows],
            "length": oracle["length"][rows],
            "reward": oracle["reward"][rows],
        }
    return out


@pytest.fixture(scope="module")
def every_action_bfs(episodes):
    """task -> (PER_TASK,) the search's lengths with every action allowed."""
    return {task: _bfs_lengths(episodes[task]["states"], objects_stay=False) for task in TASKS}


def _mismatches(ep: dict, bfs: np.ndarray) -> list[str]:
    """One line per layout whose oracle episode is not a paid success in the search's number of steps."""
    rows = []
    for j, (length, reward, best) in enumerate(zip(ep["length"], ep["reward"], bfs)):
        paid = best > 0 and reward == np.float32(1 - 0.9 * (best / PARAMS.max_steps))
        if int(length) != best or not paid:
            rows.append(
                f"layout {int(ep['index'][j])} ({MISSIONS[int(ep['states'].mission_id[j])]}): oracle {int(length)} "
                f"steps, reward {float(reward):.4f}; BFS {best} steps"
            )
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_oracle_length_equals_bfs_with_objects_in_place(episodes, task):
    rows = _mismatches(episodes[task], episodes[task]["bfs"])
    assert not rows, f"{task}: {len(rows)} of {PER_TASK} layouts differ:\n" + "\n".join(rows)


@pytest.mark.slow
def test_bfs_with_every_action_is_never_longer(episodes, every_action_bfs):
    """More actions can only shorten the search's answer (a check of the search itself)."""
    for task in TASKS:
        full, fixed = every_action_bfs[task], episodes[task]["bfs"]
        assert (full > 0).all() and (full <= fixed).all(), task


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="the oracle treats keys, balls and boxes as fixed walls; picking one up, or toggling an empty box "
    "away, is sometimes shorter: here on 62 of the 1024 layouts (19 / 18 / 6 / 19 of 256 in goto_goal / "
    "goto_object / pickup / toggle), by up to 9 steps",
)
def test_oracle_is_shortest_with_every_action(episodes, every_action_bfs):
    rows = [f"{task} {row}" for task in TASKS for row in _mismatches(episodes[task], every_action_bfs[task])]
    assert not rows, f"{len(rows)} layouts differ:\n" + "\n".join(rows)
