"""jaxgrid as a gymnax-style environment object, for code written against gymnax's API.

    env, params = jaxgrid.make("JaxGrid-GoToGoal-R1-v0")
    obs, state = env.reset(key, params)
    obs, state, reward, done, info = env.step(key, state, action, params)

`step` is one transition and, where the episode ended (terminated or truncated), the start of the next:
it then returns the new episode's first `obs` and `state`, and the finished episode's last observation in
`info["final_obs"]`. The next episode is `jaxgrid.reset(key, params)` with the step's own key, so a rollout
equals today's `jaxgrid.reset` / `jaxgrid.step` given the same keys. `step_env` is the transition alone.
Both are built on those functions, reordered as gymnax orders them (obs before state).

The env object holds only its default parameters; everything `vmap` needs is an argument. Observations
are `jaxgrid.Observation` pytrees (image (7, 7, 3) uint8, direction, mission tokens (32,), mission id).

Why not gymnax's auto-reset: it computes a full reset for every env on every step and selects it where
`done`, and a layout costs about 100 steps (see `jaxgrid.wrappers`), so a vmapped rollout would spend nearly
all its time on layouts nobody uses. Here the reset is a `lax.cond` for one env, and under `vmap` a custom
batching rule generates layouts only for the envs that ended (`_reset_where`), so a batch pays for the
episodes that finish (docs/PERFORMANCE.md, "The gymnax-style env's auto-reset"). Training at full speed
still wants the layout pool of `jaxgrid.wrappers`, which copies a pre-generated layout instead.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

from jaxgrid import spaces
from jaxgrid.constants import NUM_ACTIONS, VIEW_SIZE
from jaxgrid.env import reset as _jaxgrid_reset
from jaxgrid.env import step as _jaxgrid_step
from jaxgrid.missions import MISSION_LENGTH, NUM_MISSIONS, VOCAB_SIZE
from jaxgrid.params import EnvParams
from jaxgrid.state import EnvState, Observation

# Under vmap, layouts are generated this many rows of the batch at a time (at least one row); a step
# loops until every env that ended has its new layout, so the chunk trades wasted rows for loop trips.
RESET_CHUNK_DIVISOR = 32


def check_action(action) -> None:
    """Raise a TypeError for an action that is not an integer (a bool, a float) and a ValueError for one
    that is not a scalar in 0 .. NUM_ACTIONS - 1.

    Only concrete values are checked (a Python int, a NumPy or an un-traced JAX value, which is read back:
    one scalar transfer); inside `jit` or `vmap` the action is a tracer and passes unchecked, so the check
    never changes a compiled program.
    """
    if isinstance(action, jax.core.Tracer):
        return
    if isinstance(action, bool | np.bool_):
        raise TypeError(f"an action is an integer in 0..{NUM_ACTIONS - 1}, got the bool {action!r}")
    value = np.asarray(action)
    if not np.issubdtype(value.dtype, np.integer):
        raise TypeError(f"an action is an integer in 0..{NUM_ACTIONS - 1}, got {action!r} of dtype {value.dtype}")
    if value.shape != ():
        raise ValueError(f"one env's action is a scalar, got shape {value.shape}; for many envs, jax.vmap the step")
    if not 0 <= int(value) < NUM_ACTIONS:
        raise ValueError(f"action {int(value)} is out of range: expected 0..{NUM_ACTIONS - 1}")


def step_transition(key: jax.Array, state: EnvState, action, params: EnvParams):
    """One transition, no reset: (obs, state, reward, done, info), done = terminated | truncated.

    info: jaxgrid's (`subtask_success`, `done_action`, `reached_goal`) plus `terminated`, `truncated` and
    `discount` (0.0 where terminated, else 1.0: a truncated episode is bootstrapped)."""
    state, obs, reward, terminated, truncated, info = _jaxgrid_step(key, state, action, params)
    info = dict(info, terminated=terminated, truncated=truncated, discount=jnp.where(terminated, 0.0, 1.0))
    return obs, state, reward, terminated | truncated, info


@functools.cache
def _reset_where(params: EnvParams):
    """(done, key, state, obs) -> (state, obs): `jaxgrid.reset(key, params)` where `done`, else unchanged.

    One per `params` (hashable, static). Unbatched it is a `lax.cond`; its vmap rule generates only the
    rows that ended, `RESET_CHUNK_DIVISOR`-th of the batch per loop trip, and scatters them in."""

    def fresh(key):
        return _jaxgrid_reset(key, params)

    @custom_vmap
    def reset_where(done, key, state, obs):
        return jax.lax.cond(done, lambda: fresh(key), lambda: (state, obs))

    @reset_where.def_vmap
    def reset_where_batched(axis_size, in_batched, done, key, state, obs):
        def full(x, batched):
            return x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)

        done, key, state, obs = jax.tree.map(full, (done, key, state, obs), tuple(in_batched))
        chunk = max(1, axis_size // RESET_CHUNK_DIVISOR)

        def generate_chunk(carry):
            state, obs, pending = carry
            rows = jnp.nonzero(pending, size=chunk, fill_value=axis_size)[0]  # axis_size = no row: dropped
            new_state, new_obs = jax.vmap(fresh)(key[jnp.minimum(rows, axis_size - 1)])
            put = lambda old, new: old.at[rows].set(new, mode="drop")  # noqa: E731
            return (jax.tree.map(put, state, new_state), jax.tree.map(put, obs, new_obs),
                    pending.at[rows].set(False, mode="drop"))

        state, obs, _ = jax.lax.while_loop(lambda carry: carry[2].any(), generate_chunk, (state, obs, done))
        out = (state, obs)
        return out, jax.tree.map(lambda _: True, out)

    return reset_where


def step_auto_reset(key: jax.Array, state: EnvState, action, params: EnvParams):
    """`step_transition`, then where done the next episode from `jaxgrid.reset(key, params)`:
    (obs, state, reward, done, info) with the finished episode's last obs in `info["final_obs"]`."""
    obs, state, reward, done, info = step_transition(key, state, action, params)
    state, next_obs = _reset_where(params)(done, key, state, obs)
    return next_obs, state, reward, done, dict(info, final_obs=obs)


def reset_obs_first(key: jax.Array, params: EnvParams):
    """`jaxgrid.reset` in gymnax's order: (obs, state)."""
    state, obs = _jaxgrid_reset(key, params)
    return obs, state


_jit_reset = jax.jit(reset_obs_first, static_argnames="params")
_jit_step = jax.jit(step_auto_reset, static_argnames="params")
_jit_step_env = jax.jit(step_transition, static_argnames="params")


@dataclasses.dataclass(frozen=True)
class JaxGridEnv:
    """The gymnax-style env: `reset`, `step` (auto-reset), `step_env` (no reset), the spaces.

    Methods are jitted (params static) and take `params=None` for `default_params`. `step` and
    `step_env` check a concrete action (`check_action`) before the jitted call; under `jit`/`vmap`
    there is nothing to check and nothing is added to the program. `name` is the env id it was made from.
    """

    default_params: EnvParams = EnvParams()
    name: str = "JaxGrid"

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    def reset(self, key: jax.Array, params: EnvParams | None = None) -> tuple[Observation, EnvState]:
        return _jit_reset(key, self._params(params))

    reset_env = reset  # gymnax's name for the reset without the checks; here they are the same

    def step(self, key: jax.Array, state: EnvState, action, params: EnvParams | None = None):
        check_action(action)
        return _jit_step(key, state, action, self._params(params))

    def step_env(self, key: jax.Array, state: EnvState, action, params: EnvParams | None = None):
        check_action(action)
        return _jit_step_env(key, state, action, self._params(params))

    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        """The 7 MiniGrid actions (`jaxgrid.ACTION_NAMES`): left, right, forward, pickup, drop, toggle, done."""
        return spaces.Discrete(NUM_ACTIONS)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Dict:
        """The fields of `jaxgrid.Observation` (image values are MiniGrid codes, bounded as MiniGrid's 0..255)."""
        return spaces.Dict({
            "image": spaces.Box(0, 255, (VIEW_SIZE, VIEW_SIZE, 3), np.uint8),
            "direction": spaces.Discrete(4),
            "mission": spaces.Box(0, VOCAB_SIZE - 1, (MISSION_LENGTH,), np.int32),
            "mission_id": spaces.Discrete(NUM_MISSIONS),
        })

    def _params(self, params: EnvParams | None) -> EnvParams:
        if params is None:
            return self.default_params
        if not isinstance(params, EnvParams):
            raise TypeError(f"params must be a jaxgrid.EnvParams, got {type(params).__name__}")
        return params
