"""The public, gymnax-style functional API: `reset(key, params)` and `step(key, state, action, params)`.

Both are pure and jittable with `params` static; vmap them for many envs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgrid.dynamics import step_subtask
from jaxgrid.generator import generate
from jaxgrid.observation import observe
from jaxgrid.params import EnvParams
from jaxgrid.state import EnvState, Observation


def reset(key: jax.Array, params: EnvParams = EnvParams()) -> tuple[EnvState, Observation]:
    """A fresh solvable layout and its first observation."""
    state = generate(key, params)
    return state, observe(state, params.see_through_walls)


def step(key: jax.Array, state: EnvState, action, params: EnvParams = EnvParams()):
    """(state, obs, reward, terminated, truncated, info); `key` is unused (the dynamics are deterministic).

    Contract (not checked here: this runs under jit and vmap): `action` is an integer 0-6
    (`ACTION_NAMES`: left, right, forward, pickup, drop, toggle, done), scalar per env. Any other
    int32 is a no-op that still uses up a step, and a float is cast to int32 (3.7 -> pickup).
    `state` comes from `reset`, `step` or a checked `build_state` (agent_dir 0-3). Check actions
    from outside a jitted program before calling, as the gymnax-style env wrapper does.
    """
    del key
    state, reward, terminated, truncated, info = step_subtask(state, jnp.asarray(action, jnp.int32), params)
    return state, observe(state, params.see_through_walls), reward, terminated, truncated, info


def set_mission(state: EnvState, mission_id, params: EnvParams = EnvParams()) -> tuple[EnvState, Observation]:
    """Hand the agent a new subtask mid-episode (the hierarchical loop's switch)."""
    state = state.replace(mission_id=jnp.asarray(mission_id, jnp.int32), toggled_target=jnp.bool_(False))
    return state, observe(state, params.see_through_walls)
