"""`checked(step)`: the env step with the contract of `jaxgrid.step` checked at run time, under jit and vmap.

`jaxgrid.step` trusts its inputs (an out-of-range action is a no-op that uses up a step); the gymnax-style
env and `build_state` check theirs outside jit. Inside a jitted program, `checked` adds `checkify` checks for
the same conditions: the action is an integer in 0-6, the agent's direction in 0-3 and its cell inside the
grid, the mission one of the world's. It returns `(error, outputs)`; `error.throw()` raises the first failed
check with its message (or does nothing). Checks cost a little time: use it to debug, not to train.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import checkify

from jaxgrid.constants import GRID_SIZE, NUM_ACTIONS
from jaxgrid.env import step
from jaxgrid.missions import NUM_MISSIONS
from jaxgrid.params import EnvParams


def check_inputs(state, action) -> None:
    """checkify checks of one step's inputs (any batch shape); a non-integer action fails at trace time."""
    action = jnp.asarray(action)
    if not jnp.issubdtype(action.dtype, jnp.integer):
        raise TypeError(f"jaxgrid: action must be an integer 0-{NUM_ACTIONS - 1}, got dtype {action.dtype}")
    checkify.check(jnp.all((action >= 0) & (action < NUM_ACTIONS)),
                   f"jaxgrid: action outside 0-{NUM_ACTIONS - 1} (got {{}})", action)  # fmt: skip
    checkify.check(jnp.all((state.agent_dir >= 0) & (state.agent_dir <= 3)),
                   "jaxgrid: agent_dir outside 0-3 (got {})", state.agent_dir)  # fmt: skip
    checkify.check(jnp.all((state.agent_pos >= 0) & (state.agent_pos < GRID_SIZE)),
                   f"jaxgrid: agent_pos outside the {GRID_SIZE}x{GRID_SIZE} grid (got {{}})", state.agent_pos)  # fmt: skip
    checkify.check(jnp.all((state.mission_id >= 0) & (state.mission_id < NUM_MISSIONS)),
                   f"jaxgrid: mission_id outside 0-{NUM_MISSIONS - 1} (got {{}})", state.mission_id)  # fmt: skip


def checked(step_fn=step):
    """`step_fn` (`jaxgrid.step` or one with its signature) wrapped to return `(error, outputs)` with its
    inputs checked; jit it with `params` static as you would the step."""

    def step_with_checks(key: jax.Array, state, action, params: EnvParams = EnvParams()):
        check_inputs(state, action)
        return step_fn(key, state, action, params)

    return checkify.checkify(step_with_checks)
