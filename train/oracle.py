"""A shortest-path expert on the full state: the ceiling a trained executor is compared with.

`oracle_action(state, params)` is jittable and vmappable; it re-plans at every step:

1. An *objective*: a set of target cells to face and the action to emit there.
   go to X: face X, `done`. toggle X: face X, `toggle`, then `done` once it took effect.
   pick up X: face X, `pickup`, then `done` once X is carried. go to goal (and the complex
   missions): face the goal and step on it if it is reachable; otherwise take the
   key/box/door sequence: holding the key of a locked door on the border of the reachable
   region -> face that door and toggle; else face the nearest reachable key (pickup) or
   key-holding box (toggle) of such a door, preferring doors that open onto the goal's
   region; hands full of something useless -> drop it first.
2. A breadth-first search over poses (x, y, direction) backwards from the poses that face
   a target (value iteration to the fixed point on the 11 x 11 x 4 pose graph): turning
   costs 1, stepping costs 1, stepping through a closed door costs 2 (toggle, forward),
   as does a locked one while holding its key. The goal cell is never walked over
   except as the final step of "go to goal" (stepping on it ends any other subtask).
3. The first action of a shortest path; `toggle` instead of `forward` in front of a
   closed or unlockable door.

For the four subtasks every leg is exactly shortest among routes that leave keys, balls and
boxes where they are (tests/test_oracle_bfs.py checks it against an independent search). The
world allows more: picking up a ball in the way, or toggling an empty box away, is shorter on
about 6% of generated subtask layouts (up to 9 steps), so the "ceiling" is the ceiling of a
walker that does not move obstacles, a little below the true optimum. For complex missions the door order is greedy (nearest useful key, goal-side doors
first), which is shortest on the generator's layouts in nearly all cases but not proven so.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid.constants import (
    BOX,
    DIR_TO_VEC,
    DONE,
    DOOR,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    DROP,
    EMPTY,
    FORWARD,
    GOAL,
    KEY,
    LEFT,
    NUM_ACTIONS,
    NUM_COLOURS,
    PICKUP,
    RIGHT,
    TOGGLE,
)
from jaxgrid.missions import (
    GOTO_GOAL,
    GOTO_OBJECT,
    MISSION_KIND,
    MISSION_TARGET_COLOUR,
    MISSION_TARGET_TYPE,
)
from jaxgrid.missions import PICKUP as PICKUP_KIND
from jaxgrid.missions import TOGGLE as TOGGLE_KIND
from jaxgrid.params import EnvParams
from jaxgrid.state import EnvState

INF = np.float32(1e6)
BY_FRONT_CELL = -1  # objective action: decided by what the target cell holds (complex missions)
MAX_ITERS = 4 * 121


def _shift(a: jax.Array, dx: int, dy: int) -> jax.Array:
    """out[x, y] = a[x + dx, y + dy] (wrapping; the outer wall ring makes the wrap harmless)."""
    return jnp.roll(a, (-dx, -dy), axis=(0, 1))


def _adjacent(mask: jax.Array) -> jax.Array:
    """Cells with a 4-neighbour in `mask`."""
    return _shift(mask, 1, 0) | _shift(mask, -1, 0) | _shift(mask, 0, 1) | _shift(mask, 0, -1)


def flood(seed: jax.Array, passable: jax.Array) -> jax.Array:
    """Cells reachable from `seed` through `passable` cells (seed cells count as passable)."""

    def body(carry):
        reach, _ = carry
        grown = reach | (_adjacent(reach) & passable)
        return grown, jnp.any(grown != reach)

    return jax.lax.while_loop(lambda c: c[1], body, (seed, jnp.bool_(True)))[0]


def enter_costs(state: EnvState) -> jax.Array:
    """(11, 11) cost of stepping into each cell from a neighbour (INF = impassable)."""
    kind, colour, door = state.grid[..., 0], state.grid[..., 1], state.grid[..., 2]
    holds_key = state.carrying[0] == KEY
    is_door = kind == DOOR
    unlockable = is_door & (door == DOOR_LOCKED) & holds_key & (colour == state.carrying[1])
    cost = jnp.where((kind == EMPTY) | (is_door & (door == DOOR_OPEN)), 1.0, INF)
    cost = jnp.where((is_door & (door == DOOR_CLOSED)) | unlockable, 2.0, cost)
    return cost.astype(jnp.float32)


def target_poses(targets: jax.Array, standable: jax.Array) -> jax.Array:
    """(4, 11, 11): standable poses whose front cell is a target."""
    return jnp.stack([_shift(targets, int(dx), int(dy)) & standable for dx, dy in DIR_TO_VEC])


def pose_distances(cost: jax.Array, goal_poses: jax.Array, standable: jax.Array, exact_enough=None) -> jax.Array:
    """(4, 11, 11) steps from each pose to the nearest goal pose (>= INF where unreachable).

    Synchronous relaxation from the goal poses: after i sweeps every pose whose estimate is <= i
    is exact (an estimate is the cost of a real path, and a path of cost c has <= c edges).
    `exact_enough(d, i) -> bool` may stop the sweeps early, once the values a caller reads are
    exact (`oracle_action`: the agent's three successors); without it they run to the fixed point."""
    d0 = jnp.where(goal_poses, 0.0, INF)
    stop = (lambda d, i: jnp.bool_(False)) if exact_enough is None else exact_enough

    def sweep(d):
        left = 1.0 + jnp.roll(d, 1, axis=0)  # turning left: dir -> dir - 1
        right = 1.0 + jnp.roll(d, -1, axis=0)
        fwd = jnp.stack([_shift(cost + d[k], int(dx), int(dy)) for k, (dx, dy) in enumerate(DIR_TO_VEC)])
        new = jnp.where(standable[None], jnp.minimum(jnp.minimum(d, fwd), jnp.minimum(left, right)), INF)
        return jnp.minimum(new, INF)

    def body(carry):
        d, _, i = carry
        new = sweep(d)
        return new, jnp.any(new != d), i + 1

    def cond(carry):
        d, changed, i = carry
        return changed & (i < MAX_ITERS) & ~stop(d, i)

    return jax.lax.while_loop(cond, body, (d0, jnp.bool_(True), 0))[0]


def _goal_objective(state: EnvState, cost: jax.Array):
    """(targets, action) for "go to goal" with possibly locked doors (the complex missions)."""
    kind, colour, door = state.grid[..., 0], state.grid[..., 1], state.grid[..., 2]
    agent = jnp.zeros(kind.shape, bool).at[state.agent_pos[0], state.agent_pos[1]].set(True)
    goal = kind == GOAL
    passable = cost < INF
    reach = flood(agent, passable)
    goal_reachable = jnp.any(_adjacent(reach) & goal)

    locked = (kind == DOOR) & (door == DOOR_LOCKED)
    frontier = locked & _adjacent(reach)
    colours = jnp.arange(NUM_COLOURS)
    colour_has = lambda mask: jnp.any(mask[None] & (colour[None] == colours[:, None, None]), axis=(1, 2))  # noqa: E731
    frontier_colours = colour_has(frontier)
    # doors that open onto the goal's side (flooding from the goal through unlocked cells)
    goal_side = flood(goal, passable & ~locked)
    good_colours = colour_has(frontier & _adjacent(goal_side))

    carry_type, carry_colour = state.carrying[0], state.carrying[1]
    holding_frontier_key = (carry_type == KEY) & frontier_colours[carry_colour]
    door_targets = frontier & (colour == carry_colour)

    near = _adjacent(reach)
    key_cells = ((kind == KEY) | ((kind == BOX) & (state.box_contents == KEY))) & near
    useful = lambda wanted: key_cells & wanted[colour]  # noqa: E731
    keys_good, keys_any = useful(good_colours), useful(frontier_colours)
    key_targets = jnp.where(jnp.any(keys_good), keys_good, keys_any)
    hands_full = carry_type != 0
    # somewhere to put a useless object down: a reachable empty cell not beside a door
    drop_targets = (kind == EMPTY) & near & ~_adjacent(kind == DOOR) & ~agent

    targets = jnp.select(
        [goal_reachable, holding_frontier_key, hands_full, jnp.bool_(True)],
        [goal, door_targets, drop_targets, key_targets],
    )
    action = jnp.select([goal_reachable, holding_frontier_key, hands_full], [FORWARD, TOGGLE, DROP], BY_FRONT_CELL)
    return targets, action


def objective(state: EnvState, cost: jax.Array):
    """(targets (11, 11) bool, action at a target or BY_FRONT_CELL, finished: emit done now)."""
    mid = state.mission_id
    mkind = jnp.asarray(MISSION_KIND)[mid]
    ttype, tcolour = jnp.asarray(MISSION_TARGET_TYPE)[mid], jnp.asarray(MISSION_TARGET_COLOUR)[mid]
    kind, colour = state.grid[..., 0], state.grid[..., 1]
    target = (kind == ttype) & (colour == tcolour)
    carrying_target = (state.carrying[0] == ttype) & (state.carrying[1] == tcolour)
    goal_targets, goal_action = _goal_objective(state, cost)
    finished = ((mkind == TOGGLE_KIND) & state.toggled_target) | ((mkind == PICKUP_KIND) & carrying_target)
    targets = jnp.where(mkind == GOTO_GOAL, goal_targets, target)
    # pick up with full hands: put the other object down first (never happens from a fresh layout)
    hands_busy = (mkind == PICKUP_KIND) & (state.carrying[0] != 0) & ~carrying_target
    drop_targets = (kind == EMPTY) & ~_adjacent(kind == DOOR)
    targets = jnp.where(hands_busy, drop_targets, targets)
    action = jnp.select(
        [hands_busy, mkind == GOTO_OBJECT, mkind == TOGGLE_KIND, mkind == PICKUP_KIND],
        [DROP, DONE, TOGGLE, PICKUP],
        goal_action,
    )
    return targets, action, finished


def _by_front_cell(front_kind):
    return jnp.select(
        [front_kind == GOAL, front_kind == DOOR, front_kind == KEY, front_kind == BOX, front_kind == EMPTY],
        [FORWARD, TOGGLE, PICKUP, TOGGLE, DROP],
        DONE,
    )


def _decision(state: EnvState, early_stop: bool, objective_fn=None):
    """The pieces of the expert's choice in `state`: (finished, at_target, the action there,
    q = step cost + distance after forward / left / right, whether forward must toggle a door).
    `objective_fn(state, cost)` replaces `objective` (train/explorer.py's expert on what it saw)."""
    cost = enter_costs(state)
    ax, ay, ad = state.agent_pos[0], state.agent_pos[1], state.agent_dir
    agent = jnp.zeros(cost.shape, bool).at[ax, ay].set(True)
    standable = (cost < INF) | agent
    targets, final_action, finished = (objective if objective_fn is None else objective_fn)(state, cost)
    goals = target_poses(targets, standable)
    front = state.agent_pos + jnp.asarray(DIR_TO_VEC)[ad]
    fx, fy = front[0], front[1]

    def successor_values(d):  # forward, left, right: step cost + the successor pose's distance
        return jnp.stack([cost[fx, fy] + d[ad, fx, fy], 1.0 + d[(ad + 3) % 4, ax, ay], 1.0 + d[(ad + 1) % 4, ax, ay]])

    # after i sweeps the smallest value m is exact once m - 1 <= i, and every value still inexact is
    # then > i + 1 >= m: the argmin (and its tie-break), and every value tied with it, are the fixed point's
    exact_enough = (lambda d, i: jnp.min(successor_values(d)) <= i + 1) if early_stop else None
    dist = pose_distances(cost, goals, standable, exact_enough)
    front_kind, front_door = state.grid[fx, fy, 0], state.grid[fx, fy, 2]
    door_in_way = (front_kind == DOOR) & (front_door != DOOR_OPEN)
    act = jnp.where(final_action == BY_FRONT_CELL, _by_front_cell(front_kind), final_action)
    return finished, goals[ad, ax, ay], act, successor_values(dist), door_in_way


def oracle_action(state: EnvState, params: EnvParams | None = None, early_stop: bool = True) -> jax.Array:
    """The expert's action () int32 in `state` (one env; vmap for many). `early_stop=False` runs the
    distance sweeps to their fixed point (the same action, slower: the reference the tests compare with)."""
    del params  # the dynamics the oracle plans with are MiniGrid's; no parameter changes them
    return oracle_decision(state, early_stop)[0]


def optimal_actions(state: EnvState, early_stop: bool = True) -> jax.Array:
    """(7,) bool: the actions that start a shortest completion of the subtask in `state`, i.e.
    `oracle_action` and every move tied with it. At a target or when finished it is the oracle's one action."""
    return oracle_decision(state, early_stop)[1]


def oracle_decision(state: EnvState, early_stop: bool = True, objective_fn=None) -> tuple[jax.Array, jax.Array]:
    """(the expert's action () int32, the (7,) bool set of equally short actions) from one search.
    Ties between moves are broken forward (or toggle, a door in the way), left, right."""
    finished, at_target, act, q, door_in_way = _decision(state, early_stop, objective_fn)
    best = jnp.argmin(q)  # ties: forward first
    move = jnp.array([FORWARD, LEFT, RIGHT])[best]
    move = jnp.where((best == 0) & door_in_way, TOGGLE, move)
    move = jnp.where(q[best] >= INF, DONE, move)  # nothing reachable: give up
    action = jnp.where(finished, DONE, jnp.where(at_target, act, move)).astype(jnp.int32)
    tied = (q <= q[best]) & (q < INF)  # forward, left, right
    moves = jnp.zeros(NUM_ACTIONS, bool)
    moves = moves.at[jnp.where(door_in_way, TOGGLE, FORWARD)].set(tied[0]).at[LEFT].set(tied[1]).at[RIGHT].set(tied[2])
    single = jax.nn.one_hot(action, NUM_ACTIONS, dtype=bool)
    return action, jnp.where(finished | at_target | ~tied.any(), single, moves)
