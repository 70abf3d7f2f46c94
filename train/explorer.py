"""A shortest-path expert on what it has seen: the oracle's search on a believed world.

train/oracle.py plans on the full state, so it walks straight to objects no observation has shown.
This expert sees what an executor sees and remembers a window of it:

- **Memory**: the grid cells in the last `window` views (`window` = 4 is the executor's frame
  stack; 0 remembers every view since the episode started). `remember` adds a step's view.
- **Belief**: the true grid on remembered cells and on the outer wall (the grid's size is known),
  floor everywhere else (optimistic: an unseen wall is found by walking there).
- **Decision**: the oracle's objective on the belief while its target is in the belief (a
  target cell, or for go-to-goal the goal); otherwise the nearest unseen cell (facing a cell
  shows it, so the expert never arrives: it re-plans as the view uncovers the world, a greedy
  frontier explorer); when no unseen cell is reachable, the oracle's objective on the belief
  (a locked door to open). The search, its costs and its tie-breaks are the oracle's.

Not an optimum of the partially observed problem: a learner may exploit where the generator puts
things. Box contents are read from the state, the one thing it knows unseen (the scene text the
planner reads names them too).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid.constants import EMPTY, GOAL, GRID_SIZE
from jaxgrid.missions import GOTO_GOAL, MISSION_KIND
from jaxgrid.observation import visible_cells
from jaxgrid.state import EnvState
from jaxgrid.wrappers import N_FRAMES
from train.oracle import INF, flood, objective, oracle_decision

FRAME_STACK_WINDOW = N_FRAMES  # what the executor's observation spans
_BORDER = np.zeros((GRID_SIZE, GRID_SIZE), bool)
_BORDER[[0, -1], :] = _BORDER[:, [0, -1]] = True


def initial_memory(window: int) -> jax.Array:
    """(max(window, 1), 11, 11) bool: nothing seen yet."""
    if window < 0:
        raise ValueError(f"window must be 0 (every view) or a number of views, got {window}")
    return jnp.zeros((max(window, 1), GRID_SIZE, GRID_SIZE), bool)


def remember(memory: jax.Array, state: EnvState, window: int, see_through_walls: bool = True) -> jax.Array:
    """`memory` with this step's view added (the oldest view dropped when `window` > 0)."""
    view = visible_cells(state, see_through_walls)
    if window == 0:
        return memory | view[None]
    return jnp.concatenate([view[None], memory[:-1]])


def known_cells(memory: jax.Array) -> jax.Array:
    """(11, 11) bool: the cells of the remembered views and the outer wall."""
    return memory.any(0) | jnp.asarray(_BORDER)


def believed_state(state: EnvState, memory: jax.Array) -> EnvState:
    """`state` with every cell outside `known_cells` replaced by floor."""
    known = known_cells(memory)
    floor = jnp.array([EMPTY, 0, 0], state.grid.dtype)
    return state.replace(grid=jnp.where(known[..., None], state.grid, floor))


def _objective_on(known: jax.Array):
    """The oracle's objective, or the unknown cells while its target is unknown (see the module doc)."""

    def objective_fn(belief: EnvState, cost: jax.Array):
        targets, action, finished = objective(belief, cost)
        agent = jnp.zeros(known.shape, bool).at[belief.agent_pos[0], belief.agent_pos[1]].set(True)
        unseen = ~known & flood(agent, cost < INF)
        goal_mission = jnp.asarray(MISSION_KIND)[belief.mission_id] == GOTO_GOAL
        target_known = jnp.where(goal_mission, jnp.any(belief.grid[..., 0] == GOAL), True) & jnp.any(targets)
        explore = ~target_known & jnp.any(unseen) & ~finished
        return jnp.where(explore, unseen, targets), action, finished

    return objective_fn


def explorer_decision(state: EnvState, memory: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(action () int32, (7,) bool equally short actions) on the belief of `memory` (which must already
    hold this step's view: `remember` first). One env; vmap for many."""
    return oracle_decision(believed_state(state, memory), True, _objective_on(known_cells(memory)))


def explorer_action(state: EnvState, memory: jax.Array) -> jax.Array:
    return explorer_decision(state, memory)[0]


@functools.lru_cache(maxsize=None)
def explorer_policy(window: int, see_through_walls: bool = True):
    """A stateful batched policy for train/evaluate.py's loop: (init, act) with memory as the carry."""

    def init(states: EnvState) -> jax.Array:
        fresh = initial_memory(window)
        return jnp.broadcast_to(fresh, (states.step_count.shape[0], *fresh.shape))

    def act(policy_params, states, stacked, key, memory):
        memory = jax.vmap(lambda m, s: remember(m, s, window, see_through_walls))(memory, states)
        return jax.vmap(explorer_action)(states, memory), memory

    return init, act
