"""MiniGrid's core dynamics for actions 0-5, and the subtask logic of the `done` action.

The step touches at most one cell, the one in front of the agent, so it reads that cell
once and writes it once; every action's effect is a `where` over the same few scalars
(no branches, so vmapped envs never diverge).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid.constants import (
    BALL,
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
    PICKUP,
    RIGHT,
    TOGGLE,
)
from jaxgrid.missions import GOTO_GOAL, GOTO_OBJECT, MISSION_KIND, MISSION_TARGET_COLOUR, MISSION_TARGET_TYPE, PICKUP as PICKUP_KIND, TOGGLE as TOGGLE_KIND
from jaxgrid.params import EnvParams
from jaxgrid.state import EnvState


def reward_table(max_steps: int) -> np.ndarray:
    """R(n) = 1 - 0.9 n / max_steps, computed in float64 as MiniGrid does, stored as float32."""
    n = np.arange(max_steps + 1, dtype=np.float64)
    return (1 - 0.9 * (n / max_steps)).astype(np.float32)


def front_pos(state: EnvState) -> jax.Array:
    return state.agent_pos + jnp.asarray(DIR_TO_VEC)[state.agent_dir]


def step_world(state: EnvState, action: jax.Array, params: EnvParams):
    """Pure MiniGrid dynamics (plus the used-up key). Returns the new state and what happened."""
    step_count = state.step_count + 1
    fwd = front_pos(state)  # always inside the grid: the agent never stands on the outer wall
    fx, fy = fwd[0], fwd[1]
    cell = state.grid[fx, fy]
    kind, colour, door_state = cell[0], cell[1], cell[2]
    carry_type, carry_colour = state.carrying[0], state.carrying[1]
    empty_hands = carry_type == 0

    is_door = kind == DOOR
    can_enter = (kind == EMPTY) | (kind == GOAL) | (is_door & (door_state == DOOR_OPEN))
    moved = (action == FORWARD) & can_enter
    reached_goal = moved & (kind == GOAL)
    picked = (action == PICKUP) & ((kind == KEY) | (kind == BALL) | (kind == BOX)) & empty_hands
    dropped = (action == DROP) & (kind == EMPTY) & ~empty_hands
    toggling = action == TOGGLE
    unlocked = toggling & is_door & (door_state == DOOR_LOCKED) & (carry_type == KEY) & (carry_colour == colour)
    flipped = toggling & is_door & (door_state != DOOR_LOCKED)
    opened_box = toggling & (kind == BOX)

    contents = state.box_contents[fx, fy]
    new_cell = jnp.select(
        [picked, dropped, unlocked, flipped, opened_box],
        [
            jnp.array([EMPTY, 0, 0], jnp.uint8),
            jnp.stack([carry_type, carry_colour, jnp.uint8(0)]),
            jnp.stack([kind, colour, jnp.uint8(DOOR_OPEN)]),
            jnp.stack([kind, colour, jnp.where(door_state == DOOR_OPEN, DOOR_CLOSED, DOOR_OPEN).astype(jnp.uint8)]),
            jnp.where(contents > 0, jnp.stack([contents, colour, jnp.uint8(0)]), jnp.array([EMPTY, 0, 0], jnp.uint8)),
        ],
        cell,
    )
    new_contents = jnp.where(picked | opened_box, jnp.uint8(0), jnp.where(dropped, state.carrying[2], contents))
    carrying = jnp.where(picked, jnp.stack([kind, colour, contents]), state.carrying)
    loses_key = dropped | (unlocked & params.key_used_up)
    carrying = jnp.where(loses_key, jnp.zeros(3, jnp.uint8), carrying)

    turn = jnp.where(action == LEFT, 3, jnp.where(action == RIGHT, 1, 0))
    new_state = state.replace(
        grid=state.grid.at[fx, fy].set(new_cell),
        box_contents=state.box_contents.at[fx, fy].set(new_contents),
        agent_pos=jnp.where(moved, fwd, state.agent_pos),
        agent_dir=(state.agent_dir + turn) % 4,
        carrying=carrying,
        step_count=step_count,
    )
    events = dict(
        reached_goal=reached_goal,
        toggled=(unlocked | flipped | opened_box),
        front_type=kind,
        front_colour=colour,
    )
    return new_state, events


def step_subtask(state: EnvState, action: jax.Array, params: EnvParams):
    """One env step: world dynamics, then the subtask's success rule (SPEC A1).

    Returns (state, reward, terminated, truncated, info). In training semantics a `done`
    ends the episode, paid only if the subtask succeeded; in hierarchical semantics it
    never ends the episode and `info["subtask_success"]` tells the caller what happened.
    """
    mission_kind = jnp.asarray(MISSION_KIND)[state.mission_id]
    target_type = jnp.asarray(MISSION_TARGET_TYPE)[state.mission_id]
    target_colour = jnp.asarray(MISSION_TARGET_COLOUR)[state.mission_id]
    new_state, ev = step_world(state, action, params)
    front_is_target = (ev["front_type"] == target_type) & (ev["front_colour"] == target_colour)
    toggled_target = state.toggled_target | ((action == TOGGLE) & ev["toggled"] & front_is_target)
    new_state = new_state.replace(toggled_target=toggled_target)

    done = action == DONE
    carrying_target = (new_state.carrying[0] == target_type) & (new_state.carrying[1] == target_colour)
    success = jnp.select(
        [mission_kind == GOTO_OBJECT, mission_kind == TOGGLE_KIND, mission_kind == PICKUP_KIND],
        [front_is_target, toggled_target, carrying_target],
        False,
    )
    success = done & success & (mission_kind != GOTO_GOAL)
    paid = jnp.asarray(reward_table(params.max_steps))[jnp.minimum(new_state.step_count, params.max_steps)]
    if params.hierarchical:
        reward = jnp.where(ev["reached_goal"], paid, 0.0)
        terminated = ev["reached_goal"]
    else:
        goal_pays = ev["reached_goal"] & (mission_kind == GOTO_GOAL)
        reward = jnp.where(goal_pays | success, paid, 0.0)
        terminated = ev["reached_goal"] | done
    truncated = new_state.step_count >= params.max_steps
    info = dict(subtask_success=success, done_action=done, reached_goal=ev["reached_goal"])
    return new_state, reward.astype(jnp.float32), terminated, truncated, info
