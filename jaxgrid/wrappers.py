"""Auto-reset from a pool of pre-generated layouts, and frame stacking (4 frames unless told).

Why a pool: a fresh layout costs ~250 us (about 100 env steps), and under `vmap` a
reset inside `where` would be computed for every env on every step. Instead a pool of
P layouts (with their first observations) is generated up front; a finished env copies
a random pool row, which costs one row gather. `refresh_pool` regenerates a slice of
the pool (call it between rollouts) so that training keeps seeing new layouts.

A pool can also hold fixed start states after its fresh rows (`with_fixed_rows`): any world
states, e.g. the subtask hand-overs of complex missions (train/plan_states.py). A reset then
draws a fixed row with probability `fixed_prob`; `refresh_pool` never overwrites them. Fixed
rows may bring the frames seen before them (`history`): a hand-over in the plan loop keeps the
executor's frame stack, so an episode that starts there can start with those older frames.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from flax import struct

from jaxgrid.env import reset, step
from jaxgrid.params import EnvParams
from jaxgrid.state import EnvState, Observation

N_FRAMES = 4


@struct.dataclass
class LayoutPool:
    """states, obs: leading axis = pool size. Rows [0, fresh) are the refreshable layouts, the
    rest fixed start states (none when `fresh` is None); fixed_prob: the chance that a reset
    draws a fixed row. Both are static (a plain pool samples exactly as before)."""

    states: EnvState
    obs: Observation
    cursor: jax.Array  # next row that `refresh_pool` overwrites
    # the H frames before each row's first (image (P, H, 7, 7, 3), direction one-hot (P, H, 4), oldest first; zero
    # frames where there were none, as on every fresh row); None: every episode starts with an empty stack
    history: tuple[jax.Array, jax.Array] | None = None
    fresh: int | None = struct.field(pytree_node=False, default=None)
    fixed_prob: float = struct.field(pytree_node=False, default=0.0)

    @property
    def size(self) -> int:
        return self.states.step_count.shape[0]

    @property
    def fresh_rows(self) -> int:
        return self.size if self.fresh is None else self.fresh


@partial(jax.jit, static_argnames=("params", "size"))
def make_pool(key: jax.Array, params: EnvParams, size: int) -> LayoutPool:
    states, obs = jax.vmap(reset, in_axes=(0, None))(jax.random.split(key, size), params)
    return LayoutPool(states=states, obs=obs, cursor=jnp.int32(0))


@partial(jax.jit, static_argnames=("params", "count", "spread"))
def refresh_pool(key: jax.Array, pool: LayoutPool, params: EnvParams, count: int, spread=None) -> LayoutPool:
    """Regenerate `count` consecutive fresh rows (cyclically) starting at the cursor.

    `spread`, if given, is applied to the (count,) generator keys, e.g. a sharding constraint
    that splits the generation over devices (the rows are the same either way)."""
    size = pool.fresh_rows
    if not 0 < count <= size:
        raise ValueError(f"refresh count must be in 1..{size} (the pool's fresh rows), got {count}")
    keys = jax.random.split(key, count)
    states, obs = jax.vmap(reset, in_axes=(0, None))(keys if spread is None else spread(keys), params)
    rows = (pool.cursor + jnp.arange(count)) % size
    put = lambda old, new: old.at[rows].set(new)  # noqa: E731
    return pool.replace(
        states=jax.tree.map(put, pool.states, states),
        obs=jax.tree.map(put, pool.obs, obs),
        cursor=(pool.cursor + count) % size,
    )


def with_fixed_rows(pool: LayoutPool, states: EnvState, obs: Observation, fixed_prob: float,
                    history: tuple[jax.Array, jax.Array] | None = None) -> LayoutPool:
    """`pool` with fixed start states (leading axis F) appended after its fresh rows; a reset
    draws one of them with probability `fixed_prob` (in (0, 1]), a fresh layout otherwise.
    `history` (image (F, H, 7, 7, 3), direction one-hot (F, H, 4)): the frames before each fixed
    row's first, which a reset puts into the frame stack (the fresh rows get zero frames)."""
    if pool.fresh is not None:
        raise ValueError("this pool already holds fixed rows")
    if not 0.0 < fixed_prob <= 1.0:
        raise ValueError(f"fixed_prob must be in (0, 1], got {fixed_prob!r}")
    count = states.step_count.shape[0]
    if count == 0:
        raise ValueError("no fixed start states given")
    cat = lambda a, b: jnp.concatenate([a, jnp.asarray(b, a.dtype)])  # noqa: E731
    if history is not None:
        image, direction = history
        if image.shape[:2] != direction.shape[:2] or image.shape[0] != count or image.shape[2:] != obs.image.shape[1:]:
            raise ValueError(f"history of shapes {image.shape} and {direction.shape} does not fit {count} start states")
        history = pool_history(pool.size, history)
    return LayoutPool(
        states=jax.tree.map(cat, pool.states, states),
        obs=jax.tree.map(cat, pool.obs, obs),
        cursor=pool.cursor,
        history=history,
        fresh=pool.size,
        fixed_prob=float(fixed_prob),
    )


def pool_history(fresh_rows: int, history: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """A pool's `history` for `fresh_rows` fresh rows followed by fixed rows with `history` (image, direction):
    zero frames on the fresh rows."""
    return tuple(jnp.concatenate([jnp.zeros((fresh_rows,) + h.shape[1:], jnp.uint8), jnp.asarray(h, jnp.uint8)])
                 for h in history)  # fmt: skip


def _pool_row(pool: LayoutPool, row) -> tuple[EnvState, Observation]:
    take = lambda x: x[row]  # noqa: E731
    return jax.tree.map(take, pool.states), jax.tree.map(take, pool.obs)


def _random_rows(key: jax.Array, pool: LayoutPool, shape=()) -> jax.Array:
    if pool.fresh is None:
        return jax.random.randint(key, shape, 0, pool.size)
    # one uniform draw picks the part (u < p: fixed) and the row within it
    n_fresh, n_fixed, p = pool.fresh, pool.size - pool.fresh, pool.fixed_prob
    u = jax.random.uniform(key, shape)
    if p >= 1.0:
        return n_fresh + jnp.minimum((u * n_fixed).astype(jnp.int32), n_fixed - 1)
    fixed = n_fresh + jnp.minimum((u / p * n_fixed).astype(jnp.int32), n_fixed - 1)
    fresh = jnp.minimum(((u - p) / (1.0 - p) * n_fresh).astype(jnp.int32), n_fresh - 1)
    return jnp.where(u < p, fixed, fresh)


def reset_from_pool(key: jax.Array, pool: LayoutPool) -> tuple[EnvState, Observation]:
    return _pool_row(pool, _random_rows(key, pool))


def _auto_reset_from_row(row, state: EnvState, action, params: EnvParams, pool: LayoutPool):
    next_state, obs, reward, terminated, truncated, info = step(None, state, action, params)
    fresh_state, fresh_obs = _pool_row(pool, row)
    ended = terminated | truncated
    pick = lambda new, old: jnp.where(ended, new, old)  # noqa: E731
    info = dict(info, final_obs=obs)
    return (
        jax.tree.map(pick, fresh_state, next_state),
        jax.tree.map(pick, fresh_obs, obs),
        reward,
        terminated,
        truncated,
        info,
    )


def auto_reset_step(key: jax.Array, state: EnvState, action, params: EnvParams, pool: LayoutPool):
    """`step`, and if the episode ended, continue from a random pool layout (one env).

    The returned obs is the next episode's first obs where an episode ended; the last
    obs of the finished episode is in `info["final_obs"]` (for truncation bootstrapping).
    """
    return _auto_reset_from_row(_random_rows(key, pool), state, action, params, pool)


@partial(jax.jit, static_argnames="params")
def vec_auto_reset_step(key: jax.Array, states: EnvState, actions, params: EnvParams, pool: LayoutPool):
    """`auto_reset_step` over a batch of envs with one key: the pool rows are drawn in one call
    instead of splitting a key per env (which costs about a fifth of a step). Jitted, like the
    other batch helpers here (called from Python, op-by-op dispatch would compile every op)."""
    rows = _random_rows(key, pool, actions.shape)
    return jax.vmap(_auto_reset_from_row, in_axes=(0, 0, 0, None, None))(rows, states, actions, params, pool)


# --- Frame stacking ----------------------------------------------------------------


@struct.dataclass
class StackedObservation:
    """image (F, 7, 7, 3) uint8 oldest first; direction (F, 4) uint8 one-hot rows, zero rows
    before the episode start; mission (32,) and mission_id () of the current frame. F = N_FRAMES
    (the paper's 4) unless a longer stack was asked for; `frames` reads it from the shapes."""

    image: jax.Array
    direction: jax.Array
    mission: jax.Array
    mission_id: jax.Array

    @property
    def frames(self) -> int:
        return self.direction.shape[-2]


def _frame_direction(direction: jax.Array) -> jax.Array:
    return jax.nn.one_hot(direction, 4, dtype=jnp.uint8)


def stack_first(obs: Observation, frames: int = N_FRAMES) -> StackedObservation:
    """The stack at an episode's first step: `frames` - 1 zero frames, then `obs`."""
    if frames < 1:
        raise ValueError(f"a frame stack needs at least 1 frame, got {frames}")
    image = jnp.zeros((frames,) + obs.image.shape, obs.image.dtype).at[-1].set(obs.image)
    direction = jnp.zeros((frames, 4), jnp.uint8).at[-1].set(_frame_direction(obs.direction))
    return StackedObservation(image=image, direction=direction, mission=obs.mission, mission_id=obs.mission_id)


def stack_push(stacked: StackedObservation, obs: Observation, restart=False) -> StackedObservation:
    """Shift `obs` in as the newest frame; where `restart`, the older frames become zeros."""
    keep = jnp.logical_not(restart)
    image = jnp.concatenate([jnp.where(keep, stacked.image[1:], jnp.uint8(0)), obs.image[None]])
    direction = jnp.concatenate(
        [jnp.where(keep, stacked.direction[1:], jnp.uint8(0)), _frame_direction(obs.direction)[None]]
    )
    return StackedObservation(image=image, direction=direction, mission=obs.mission, mission_id=obs.mission_id)


# --- The training env: auto-reset from a pool + frame stack --------------------------


@struct.dataclass
class TrainState:
    env: EnvState
    obs: StackedObservation


def _stack_from_row(pool: LayoutPool, row, obs: Observation, frames: int) -> StackedObservation:
    """The stack at the first step of an episode from pool row `row`: `stack_first`, with the row's
    history (its last `frames` - 1 frames; zero frames before those it has) as the older frames."""
    stacked = stack_first(obs, frames)
    if pool.history is None or frames == 1:
        return stacked
    image, direction = (h[row][-(frames - 1) :] for h in pool.history)
    n = image.shape[0]  # the history may be shorter than the stack
    return stacked.replace(image=stacked.image.at[frames - 1 - n : frames - 1].set(image),
                           direction=stacked.direction.at[frames - 1 - n : frames - 1].set(direction))  # fmt: skip


def train_reset(key: jax.Array, pool: LayoutPool, frames: int = N_FRAMES) -> TrainState:
    row = _random_rows(key, pool)
    state, obs = _pool_row(pool, row)
    return TrainState(env=state, obs=_stack_from_row(pool, row, obs, frames))


def _train_step_from_row(row, state: TrainState, action, params: EnvParams, pool: LayoutPool):
    env, obs, reward, terminated, truncated, info = _auto_reset_from_row(row, state.env, action, params, pool)
    ended = terminated | truncated
    final = stack_push(state.obs, info["final_obs"])
    if pool.history is None:
        stacked = stack_push(state.obs, obs, restart=ended)
    else:
        first = _stack_from_row(pool, row, obs, state.obs.frames)
        stacked = jax.tree.map(lambda a, b: jnp.where(ended, a, b), first, stack_push(state.obs, obs))
    info = dict(info, final_obs=final)
    return TrainState(env=env, obs=stacked), stacked, reward, terminated, truncated, info


def train_step(key: jax.Array, state: TrainState, action, params: EnvParams, pool: LayoutPool):
    """One auto-resetting, frame-stacked step: (state, stacked obs, reward, terminated, truncated, info).

    `info["final_obs"]` is the finished episode's last *stacked* obs where an episode ended.
    """
    return _train_step_from_row(_random_rows(key, pool), state, action, params, pool)


@partial(jax.jit, static_argnames=("num_envs", "frames"))
def vec_train_reset(key: jax.Array, pool: LayoutPool, num_envs: int, frames: int = N_FRAMES) -> TrainState:
    """`num_envs` training envs started from random pool rows."""
    rows = _random_rows(key, pool, (num_envs,))
    states, obs = _pool_row(pool, rows)
    return TrainState(env=states, obs=jax.vmap(lambda r, o: _stack_from_row(pool, r, o, frames))(rows, obs))


@partial(jax.jit, static_argnames="params")
def vec_train_step(key: jax.Array, states: TrainState, actions, params: EnvParams, pool: LayoutPool):
    """`train_step` over a batch of envs with one key (see `vec_auto_reset_step`); jitted."""
    rows = _random_rows(key, pool, actions.shape)
    return jax.vmap(_train_step_from_row, in_axes=(0, 0, 0, None, None))(rows, states, actions, params, pool)
