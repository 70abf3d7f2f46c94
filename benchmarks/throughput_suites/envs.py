"""The env suites of benchmarks/throughput.py: jaxgrid (and its step breakdown), navix, XLand-MiniGrid
and the original python minigrid, all with random actions.

Every JAX measurement goes through one harness (`time_jax_scan`): a jitted `lax.scan` of K
steps over a vmapped batch, compiled ahead of time (timed apart as `compile_s`), run once
untimed, then timed R times; the record holds the median.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.throughput_suites.base import SKIPPED, BenchConfig, progress, record, register

# --- the one timing harness for every JAX env ------------------------------------------


def time_jax_scan(step_batch, carry, aux, n_envs: int, n_actions: int, scan_steps: int, repeats: int,
                  key: jax.Array) -> dict:
    """Time `scan_steps` steps of `step_batch(key, carry, actions, aux) -> (carry, reward (n,), done (n,))`.

    `aux` (e.g. a layout pool) is a jit argument rather than a closed-over constant, so it
    is not baked into the program. Returns steps_per_s (median over repeats), compile_s,
    median_repeat_s, scan_steps, repeats and episodes_per_step.
    """

    def run(carry, key, aux):
        def body(c, _):
            carry, key, reward_sum, episodes = c
            key, k_act, k_env = jax.random.split(key, 3)
            actions = jax.random.randint(k_act, (n_envs,), 0, n_actions)
            carry, reward, done = step_batch(k_env, carry, actions, aux)
            return (carry, key, reward_sum + reward.sum(), episodes + done.sum(dtype=jnp.int32)), None

        init = (carry, key, jnp.float32(0), jnp.int32(0))
        return jax.lax.scan(body, init, None, length=scan_steps)[0]

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(carry, key, aux).compile()
    compile_s = time.perf_counter() - t0

    out = jax.block_until_ready(compiled(carry, key, aux))  # warm-up, untimed
    times, episodes = [], []
    for _ in range(repeats):
        carry, key = out[0], out[1]
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(carry, key, aux))
        times.append(time.perf_counter() - t0)
        episodes.append(int(out[3]))
    median_s = statistics.median(times)
    return dict(steps_per_s=n_envs * scan_steps / median_s, best_steps_per_s=n_envs * scan_steps / min(times),
                compile_s=compile_s, median_repeat_s=median_s, scan_steps=scan_steps, repeats=repeats,
                episodes_per_step=statistics.median(episodes) / (n_envs * scan_steps))


# --- jaxgrid ---------------------------------------------------------------------------

JAXGRID_VIEWS = {"see-through": True, "occluded": False}


@functools.lru_cache(maxsize=4)
def layout_pool(size: int, seed: int, see_through_walls: bool):
    """(pool, seconds to make it). One jitted generation serves both view modes: layouts
    do not depend on the view, so the occluded pool re-observes the same states (a second
    compile of the generator saved). Cached across rows; the seconds include compiling the
    generator the first time."""
    import jaxgrid
    from jaxgrid import wrappers as W

    if not see_through_walls:
        pool, pool_s = layout_pool(size, seed, True)
        t0 = time.perf_counter()
        obs = jax.jit(jax.vmap(jaxgrid.observe, in_axes=(0, None)), static_argnums=1)(pool.states, False)
        return jax.block_until_ready(pool.replace(obs=obs)), pool_s + time.perf_counter() - t0
    t0 = time.perf_counter()
    lowered = jax.jit(W.make_pool, static_argnums=(1, 2)).lower(jax.random.PRNGKey(seed), jaxgrid.EnvParams(), size)
    try:  # the pool is made once, untimed: a cheaper compile beats a faster generator here
        make = lowered.compile(compiler_options={"xla_backend_optimization_level": 0})
    except Exception:
        make = lowered.compile()
    pool = jax.block_until_ready(make(jax.random.PRNGKey(seed)))
    return pool, time.perf_counter() - t0


JAXGRID_MODES = {
    "auto_reset": "jaxgrid vec_auto_reset_step",
    "train": "jaxgrid vec_train_step (4-frame stack)",
    # breakdown modes (the jaxgrid-breakdown suite): remove parts to see what the step costs
    "step": "jaxgrid step, no auto-reset",
    "dynamics": "jaxgrid step, obs unused (dynamics)",
    # the gymnax-style env (jaxgrid.make): a fresh layout per episode, generated only where one ended,
    # against gymnax's way of generating one for every env on every step and selecting it where done
    "gymnax": "jaxgrid.make(id) env.step",
    "gymnax_select": "step + reset selected where done",
}
GYMNAX_ENVS = 256  # the gymnax rows' batch: the select variant generates this many layouts per step


def measure_jaxgrid(n_envs: int, scan_steps: int, repeats: int, *, see_through_walls: bool = True,
                    mode: str = "auto_reset", pool_size: int = 1024, seed: int = 0) -> dict:
    """jaxgrid with random actions. mode "auto_reset": `vec_auto_reset_step` from a layout pool
    made before timing (one key per batch per step, as the training loop uses it);
    "train": the 4-frame training env `vec_train_step`; "step": plain `step`, no
    reset; "dynamics": `step` with the observation left unused, so XLA drops it; "gymnax": the
    gymnax-style `env.step` of jaxgrid/functional_env.py (a fresh layout where an episode ends);
    "gymnax_select": the same episodes the way gymnax auto-resets (a layout for every env, every step)."""
    import jaxgrid
    from jaxgrid import wrappers as W

    if mode not in JAXGRID_MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(JAXGRID_MODES)}")
    params = jaxgrid.EnvParams(see_through_walls=see_through_walls)
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed + 1))
    pool, pool_s = layout_pool(pool_size, seed, see_through_walls)
    reset_keys = jax.random.split(k_reset, n_envs)
    if mode == "train":
        carry = W.vec_train_reset(k_reset, pool, n_envs)

        def step_batch(key, state, actions, pool):
            state, _, reward, terminated, truncated, _ = W.vec_train_step(key, state, actions, params, pool)
            return state, reward, terminated | truncated  # the stacked obs is part of the state
    elif mode == "auto_reset":
        carry = jax.vmap(W.reset_from_pool, in_axes=(0, None))(reset_keys, pool)

        def step_batch(key, carry, actions, pool):
            state, obs, reward, terminated, truncated, _ = W.vec_auto_reset_step(key, carry[0], actions, params, pool)
            return (state, obs), reward, terminated | truncated
    elif mode in ("gymnax", "gymnax_select"):
        from jaxgrid.functional_env import step_auto_reset

        carry = jax.vmap(W.reset_from_pool, in_axes=(0, None))(reset_keys, pool)  # first layouts: any will do

        def step_batch(key, carry, actions, pool):
            keys = jax.random.split(key, n_envs)
            if mode == "gymnax":
                obs, state, reward, done, _ = jax.vmap(step_auto_reset, in_axes=(0, 0, 0, None))(
                    keys, carry[0], actions, params)
                return (state, obs), reward, done
            state, obs, reward, terminated, truncated, _ = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))(
                None, carry[0], actions, params)
            done = terminated | truncated
            fresh = jax.vmap(jaxgrid.reset, in_axes=(0, None))(keys, params)
            pick = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)  # noqa: E731
            return jax.tree.map(pick, fresh, (state, obs)), reward, done
    else:
        carry = jax.vmap(W.reset_from_pool, in_axes=(0, None))(reset_keys, pool)
        step = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))  # its key is unused

        def step_batch(key, carry, actions, pool):
            state, obs, reward, terminated, truncated, _ = step(key, carry[0], actions, params)
            return (state, carry[1] if mode == "dynamics" else obs), reward, terminated | truncated

    result = time_jax_scan(step_batch, carry, pool, n_envs, jaxgrid.NUM_ACTIONS, scan_steps, repeats, k_run)
    return dict(result, pool_size=pool_size, pool_make_s=pool_s)


@register("jaxgrid")
def jaxgrid_suite(cfg: BenchConfig) -> list[dict]:
    variants = [("auto_reset", view, cfg.batch_sizes) for view in JAXGRID_VIEWS]
    variants.append(("train", "see-through", cfg.secondary_sizes()))
    return _jaxgrid_rows(cfg, variants)


@register("jaxgrid-breakdown", default=False)
def jaxgrid_breakdown_suite(cfg: BenchConfig) -> list[dict]:
    """What a step costs, at the largest batch size: auto-reset vs plain step vs dynamics,
    and the harness's own floor (scan + random actions, no env); then, at `GYMNAX_ENVS` envs over
    `cfg.min_scan` steps, the gymnax-style env's fresh-layout auto-reset against gymnax's select."""
    n = max(cfg.batch_sizes)
    variants = [(mode, view, (n,)) for view in JAXGRID_VIEWS for mode in ("auto_reset", "step", "dynamics")]
    rows = _jaxgrid_rows(cfg, variants, suite="jaxgrid-breakdown")
    gymnax_cfg = dataclasses.replace(cfg, max_scan=cfg.min_scan)
    rows += _jaxgrid_rows(gymnax_cfg, [(mode, "see-through", (GYMNAX_ENVS,)) for mode in ("gymnax", "gymnax_select")],
                          suite="jaxgrid-breakdown")

    def no_env(key, count, actions, aux):
        return count + actions, jnp.zeros(n), jnp.zeros(n, bool)

    result = time_jax_scan(no_env, jnp.zeros(n, jnp.int32), None, n, 7, cfg.scan_length(n), cfg.repeats,
                           jax.random.PRNGKey(cfg.seed))
    rows.append(record("jaxgrid-breakdown", "harness only (scan + randint)", "-", n, **result))
    progress(rows[-1])
    return rows


def _jaxgrid_rows(cfg: BenchConfig, variants, suite: str = "jaxgrid") -> list[dict]:
    rows = []
    for mode, view, sizes in variants:
        for n in sizes:
            result = measure_jaxgrid(n, cfg.scan_length(n), cfg.repeats, see_through_walls=JAXGRID_VIEWS[view],
                                     mode=mode, pool_size=cfg.pool_size, seed=cfg.seed)
            rows.append(record(suite, JAXGRID_MODES[mode], view, n, **result))
            progress(rows[-1])
    return rows


# --- navix -----------------------------------------------------------------------------

# DoorKey-8x8 is the reference for the ratio column; navix 0.7.4 has no ObstructedMaze, and
# KeyCorridorS3R3 (three rooms, a locked door, a key) is its closest multi-room env. Which
# of them run is `BenchConfig.navix_envs`.
NAVIX_REFERENCE = "Navix-DoorKey-8x8-v0"
NAVIX_VIEW = "first-person (see-through)"


@functools.lru_cache(maxsize=None)
def _navix_env(name: str):
    import navix as nx

    env = nx.make(name, observation_fn=nx.observations.symbolic_first_person)
    return env, jax.jit(env.reset)


def measure_navix(name: str, n_envs: int, scan_steps: int, repeats: int, *, seed: int = 0) -> dict:
    """navix with its own auto-reset (`Environment.step` does `lax.cond(done, reset, _step)`,
    which becomes a select under vmap) and the 7x7 egocentric symbolic view that is the
    closest to jaxgrid's observation (navix's first-person view has no occlusion)."""
    env, reset_one = _navix_env(name)
    k_reset, k_env, k_run = jax.random.split(jax.random.PRNGKey(seed), 3)
    # One compiled single-env reset, tiled to the batch with a distinct reset key per env:
    # a vmapped reset would cost a compile per batch size, and the first layouts do not
    # matter to the timing (every later episode gets its own key's layout).
    first = reset_one(k_reset)
    carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_envs,) + jnp.shape(x)), first)
    carry = carry.replace(state=carry.state.replace(key=jax.random.split(k_env, n_envs)))
    env_step = jax.vmap(env.step)

    def step_batch(key, timestep, actions, aux):
        del key, aux  # navix keeps its reset key in the state
        timestep = env_step(timestep, actions)
        return timestep, timestep.reward, timestep.step_type > 0

    return time_jax_scan(step_batch, carry, None, n_envs, len(env.action_set), scan_steps, repeats, k_run)


@register("navix")
def navix_suite(cfg: BenchConfig) -> list[dict]:
    try:
        import navix  # noqa: F401
    except ImportError:
        return [record("navix", name, NAVIX_VIEW, n, status=SKIPPED) for name, n in _navix_rows(cfg)]
    rows = []
    for name, n in _navix_rows(cfg):
        try:
            result = measure_navix(name, n, cfg.scan_length(n), cfg.repeats, seed=cfg.seed)
            rows.append(record("navix", name, NAVIX_VIEW, n, **result))
        except Exception as err:  # an optional comparison must not sink the whole run
            rows.append(record("navix", name, NAVIX_VIEW, n, status=f"error: {type(err).__name__}: {err}"))
        progress(rows[-1])
    return rows


def _navix_rows(cfg: BenchConfig) -> list[tuple[str, int]]:
    """(env, n_envs) pairs: the reference env at every batch size, the others at the secondary sizes."""
    return [(name, n) for name in cfg.navix_envs
            for n in (cfg.batch_sizes if name == NAVIX_REFERENCE else cfg.secondary_sizes())]


# --- XLand-MiniGrid -------------------------------------------------------------------

XMINIGRID_ENV = "MiniGrid-DoorKey-8x8"
XMINIGRID_LABEL = f"xminigrid {XMINIGRID_ENV}"  # the table's env column (python minigrid's rows say MiniGrid-...)
XMINIGRID_VIEWS = {False: "first-person (see-through)", True: "first-person (occluded)"}


@functools.lru_cache(maxsize=None)
def _xminigrid_env(name: str):
    import xminigrid
    from xminigrid.wrappers import GymAutoResetWrapper

    env, params = xminigrid.make(name)
    env = GymAutoResetWrapper(env)
    return env, params, jax.jit(functools.partial(env.reset, params))


def measure_xminigrid(name: str, n_envs: int, scan_steps: int, repeats: int, *, occluded: bool = False,
                      seed: int = 0) -> dict:
    """XLand-MiniGrid with its own auto-reset (`GymAutoResetWrapper`: `lax.cond(last, reset, ...)`) and its
    7x7 symbolic view, see-through as it steps by default; `occluded` replaces the view with its MiniGrid
    occlusion (`minigrid_field_of_view`, not wired into its envs), so that row also pays for the see-through
    view the step computes."""
    from xminigrid.core.observation import minigrid_field_of_view

    env, params, reset_one = _xminigrid_env(name)
    k_reset, k_env, k_run = jax.random.split(jax.random.PRNGKey(seed), 3)
    first = reset_one(k_reset)  # tiled with a distinct key per env, as for navix: one compile for every batch
    carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_envs,) + jnp.shape(x)), first)
    carry = carry.replace(state=carry.state.replace(key=jax.random.split(k_env, n_envs)))

    def step_one(timestep, action):
        timestep = env.step(params, timestep, action)
        if occluded:
            view = params.view_size
            timestep = timestep.replace(observation=minigrid_field_of_view(timestep.state.grid, timestep.state.agent, view, view))
        return timestep

    env_step = jax.vmap(step_one)

    def step_batch(key, timestep, actions, aux):
        del key, aux  # the reset key lives in the state
        timestep = env_step(timestep, actions)
        return timestep, timestep.reward, timestep.last()

    return time_jax_scan(step_batch, carry, None, n_envs, env.num_actions(params), scan_steps, repeats, k_run)


@register("xminigrid")
def xminigrid_suite(cfg: BenchConfig) -> list[dict]:
    """DoorKey-8x8 see-through at every batch size, occluded at the secondary sizes."""
    runs = [(False, n) for n in cfg.batch_sizes] + [(True, n) for n in cfg.secondary_sizes()]
    try:
        import xminigrid  # noqa: F401
    except ImportError:
        return [record("xminigrid", XMINIGRID_LABEL, XMINIGRID_VIEWS[o], n, status=SKIPPED) for o, n in runs]
    rows = []
    for occluded, n in runs:
        try:
            result = measure_xminigrid(XMINIGRID_ENV, n, cfg.scan_length(n), cfg.repeats, occluded=occluded, seed=cfg.seed)
            rows.append(record("xminigrid", XMINIGRID_LABEL, XMINIGRID_VIEWS[occluded], n, **result))
        except Exception as err:  # an optional comparison must not sink the whole run
            rows.append(record("xminigrid", XMINIGRID_LABEL, XMINIGRID_VIEWS[occluded], n,
                               status=f"error: {type(err).__name__}: {err}"))  # fmt: skip
        progress(rows[-1])
    return rows


# --- python minigrid -------------------------------------------------------------------

MINIGRID_ENVS = ("MiniGrid-DoorKey-8x8-v0", "MiniGrid-KeyCorridorS3R3-v0")
MINIGRID_REFERENCE = "MiniGrid-DoorKey-8x8-v0"
MINIGRID_VIEW = "first-person (occluded)"


def measure_minigrid(name: str, steps: int, repeats: int, *, seed: int = 0) -> dict:
    """One python env from `gymnasium.make`, random actions, reset on terminated or truncated."""
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the envs)

    env = gym.make(name)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    times, episodes = [], []
    for _ in range(repeats):
        actions = rng.integers(0, env.action_space.n, size=steps).tolist()
        ended = 0
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
                ended += 1
        times.append(time.perf_counter() - t0)
        episodes.append(ended)
    env.close()
    median_s = statistics.median(times)
    return dict(steps_per_s=steps / median_s, best_steps_per_s=steps / min(times), median_repeat_s=median_s,
                scan_steps=steps, repeats=repeats,
                episodes_per_step=statistics.median(episodes) / steps)


@register("minigrid")
def minigrid_suite(cfg: BenchConfig) -> list[dict]:
    try:
        import gymnasium  # noqa: F401
        import minigrid  # noqa: F401
    except ImportError:
        return [record("minigrid", name, MINIGRID_VIEW, 1, status=SKIPPED) for name in MINIGRID_ENVS]
    rows = []
    for name in MINIGRID_ENVS:
        try:
            result = measure_minigrid(name, cfg.python_steps, cfg.python_repeats, seed=cfg.seed)
            rows.append(record("minigrid", name, MINIGRID_VIEW, 1, **result))
        except Exception as err:
            rows.append(record("minigrid", name, MINIGRID_VIEW, 1, status=f"error: {type(err).__name__}: {err}"))
        progress(rows[-1])
    return rows
