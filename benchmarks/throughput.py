"""Env and PPO training throughput, side by side: jaxgrid vs navix vs the original python
`minigrid`, and our PPO vs stable-baselines3's on minigrid.

    python benchmarks/throughput.py            # full run (~20 minutes on 2 cores)
    python benchmarks/throughput.py --quick    # a few minutes; what CI runs after the tests
    python benchmarks/throughput.py --json out.json --only jaxgrid navix
    python benchmarks/throughput.py --quick --only ppo sb3   # the training rows alone

Every JAX measurement goes through one harness (`time_jax_scan`): a jitted `lax.scan` of K
steps over a vmapped batch, random actions drawn as one `randint` of shape (n,) per step
from a key carried in the scan, compiled ahead of time (timed separately as `compile_s`),
run once untimed, then timed R times with `block_until_ready`; the record holds the median.
The carry (env state, last observation, reward sum, finished-episode count) is returned, so
XLA cannot drop the env or its observation as dead code.

Extension point: a suite is a function `suite(cfg: BenchConfig) -> list[dict]` registered
with `@register("name")`; each dict is one table row (see `record`).

PPO training (suites `ppo` and `sb3`, their own table): ours is train/ppo.py's update, timed
phase by phase (rollout, learning epochs, pool refresh; `measure_ppo`); the baseline is SB3's
`PPO.learn` with a torch copy of the executor network on the real minigrid (`measure_sb3`;
needs the `sb3` extra, else its rows are skipped with a note). Both use SPEC B4's
hyperparameters and 4 epochs; the ratio is env-steps/s over the first SB3 row's. On one
device by default; XLA_FLAGS=--xla_force_host_platform_device_count=2 runs ours sharded over
two, as train/ppo.py is run on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

# --- configuration -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """How much to measure. `steps_per_repeat` is the target number of env steps in one
    timed repeat; the scan length is that divided by the batch size, clipped to
    [min_scan, max_scan], so small batches still run long enough to time."""

    batch_sizes: tuple[int, ...] = (1, 64, 1024, 4096)
    steps_per_repeat: int = 1_000_000
    min_scan: int = 100
    max_scan: int = 2000
    repeats: int = 5
    pool_size: int = 1024
    python_steps: int = 5000  # per repeat, for the python minigrid loop
    python_repeats: int = 5
    seed: int = 0
    # secondary rows (the frame-stacked env, navix's second env) run at these sizes; None = batch_sizes
    secondary_batch_sizes: tuple[int, ...] | None = None
    navix_envs: tuple[str, ...] = ("Navix-DoorKey-8x8-v0", "Navix-KeyCorridorS3R3-v0")  # the first is the reference
    # PPO training (the ppo and sb3 suites): ours at these env counts x ppo_steps, timed over ppo_updates updates
    ppo_envs: tuple[int, ...] = (1024, 4096)
    ppo_steps: int = 16
    ppo_updates: int = 3
    ppo_task: str = "all"  # the main rows (every ppo_envs) and the SB3 ratio's numerator
    # one more row each at ppo_envs[0]: a one-mission task, where the mission GRU table is a single row
    ppo_extra_tasks: tuple[str, ...] = ("goto_goal",)
    ppo_pool_size: int = 4096
    # host devices for ours (a mesh, as `train` shards): None = one per CPU core, the way train/ppo.py is
    # run on a CPU (XLA_FLAGS=--xla_force_host_platform_device_count=2 on 2 cores; ~3x one device here).
    # More devices than this process has: the ppo suite runs in a child process with that XLA flag,
    # so the env rows keep one device.
    ppo_devices: int | None = None
    # population-based training (the pbt suite): P agents of pbt_envs envs x ppo_steps each, one vmapped update;
    # a population that divides over the devices is sharded over them, and pbt_single_device adds that P on one
    # device (the scaling ratio)
    pbt_populations: tuple[int, ...] = (1, 4, 16)
    pbt_envs: int = 256
    pbt_updates: int = 3
    pbt_single_device: int | None = 4
    # stable-baselines3: 16 envs x sb3_n_steps per update (the original: 1024), sb3_updates per timed repeat
    sb3_envs: int = 16
    sb3_n_steps: int = 1024
    sb3_updates: int = 1
    sb3_repeats: int = 3
    sb3_variants: tuple[str, ...] = ("distinct", "per-sample")  # how the torch network runs the mission GRU
    # torch intra-op threads; None = torch's default (one per core). One: with 2 on this 2-core machine
    # beside other work, OpenMP's spinning threads made a batch-16 forward pass ~10x slower
    sb3_torch_threads: int | None = 1

    def secondary_sizes(self) -> tuple[int, ...]:
        return self.batch_sizes if self.secondary_batch_sizes is None else self.secondary_batch_sizes

    def scan_length(self, n_envs: int) -> int:
        return int(min(self.max_scan, max(self.min_scan, self.steps_per_repeat // n_envs)))


FULL = BenchConfig()
QUICK = BenchConfig(batch_sizes=(1, 64, 4096), steps_per_repeat=100_000, min_scan=20, max_scan=500, repeats=3,
                    pool_size=512, python_steps=2000, python_repeats=3, secondary_batch_sizes=(4096,),
                    navix_envs=("Navix-DoorKey-8x8-v0",),  # each navix compile costs 10-20 s here
                    ppo_envs=(1024,), ppo_updates=2, ppo_pool_size=1024,  # PPO compiles for ~1 minute
                    pbt_envs=64, pbt_updates=2,
                    sb3_n_steps=128)  # the same 256-sample minibatches, shorter rollouts
SMOKE = BenchConfig(batch_sizes=(8,), steps_per_repeat=80, min_scan=10, max_scan=10, repeats=1, pool_size=16,
                    python_steps=20, python_repeats=1, ppo_envs=(8,), ppo_steps=4, ppo_updates=1, ppo_pool_size=16,
                    ppo_devices=1, pbt_populations=(1, 2), pbt_envs=8, pbt_updates=1, pbt_single_device=None,
                    sb3_envs=2, sb3_n_steps=16, sb3_updates=1, sb3_repeats=1, sb3_variants=("distinct",))

SKIPPED = "skipped (not installed)"


def record(suite: str, env: str, view: str, n_envs: int, **fields) -> dict:
    """One table row. Keys carry their units; `steps_per_s` is None for skipped rows."""
    row = dict(suite=suite, env=env, view=view, n_envs=n_envs, steps_per_s=None, best_steps_per_s=None, compile_s=None,
               median_repeat_s=None, scan_steps=None, repeats=None, episodes_per_step=None, status="ok")
    row.update(fields)
    return row


# --- suite registry ------------------------------------------------------------------

SUITES: dict[str, Callable[[BenchConfig], list[dict]]] = {}
DEFAULT_SUITES: list[str] = []  # what a plain run (and --quick) runs, in order


def register(name: str, default: bool = True):
    """Add a suite `fn(cfg) -> list of records`; `default=False` runs it only under --only."""
    def add(fn):
        if name in SUITES:
            raise ValueError(f"suite {name!r} registered twice")
        SUITES[name] = fn
        if default:
            DEFAULT_SUITES.append(name)
        return fn
    return add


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
    do not depend on the view, so the occluded pool re-observes the same states (this
    saves a second compile of the generator, ~10-20 s of CPU). Cached across rows; the
    seconds include compiling the generator the first time."""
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
}


def measure_jaxgrid(n_envs: int, scan_steps: int, repeats: int, *, see_through_walls: bool = True,
                    mode: str = "auto_reset", pool_size: int = 1024, seed: int = 0) -> dict:
    """jaxgrid with random actions. mode "auto_reset": `vec_auto_reset_step` from a layout pool
    made before timing (one key per batch per step, as the training loop uses it);
    "train": the 4-frame training env `vec_train_step`; "step": plain `step`, no
    reset; "dynamics": `step` with the observation left unused, so XLA drops it."""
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
    and the harness's own floor (scan + random actions, no env)."""
    n = max(cfg.batch_sizes)
    variants = [(mode, view, (n,)) for view in JAXGRID_VIEWS for mode in ("auto_reset", "step", "dynamics")]
    rows = _jaxgrid_rows(cfg, variants, suite="jaxgrid-breakdown")

    def no_env(key, count, actions, aux):
        return count + actions, jnp.zeros(n), jnp.zeros(n, bool)

    result = time_jax_scan(no_env, jnp.zeros(n, jnp.int32), None, n, 7, cfg.scan_length(n), cfg.repeats,
                           jax.random.PRNGKey(cfg.seed))
    rows.append(record("jaxgrid-breakdown", "harness only (scan + randint)", "-", n, **result))
    _progress(rows[-1])
    return rows


def _jaxgrid_rows(cfg: BenchConfig, variants, suite: str = "jaxgrid") -> list[dict]:
    rows = []
    for mode, view, sizes in variants:
        for n in sizes:
            result = measure_jaxgrid(n, cfg.scan_length(n), cfg.repeats, see_through_walls=JAXGRID_VIEWS[view],
                                     mode=mode, pool_size=cfg.pool_size, seed=cfg.seed)
            rows.append(record(suite, JAXGRID_MODES[mode], view, n, **result))
            _progress(rows[-1])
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
        _progress(rows[-1])
    return rows


def _navix_rows(cfg: BenchConfig) -> list[tuple[str, int]]:
    """(env, n_envs) pairs: the reference env at every batch size, the others at the secondary sizes."""
    return [(name, n) for name in cfg.navix_envs
            for n in (cfg.batch_sizes if name == NAVIX_REFERENCE else cfg.secondary_sizes())]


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
        _progress(rows[-1])
    return rows


# --- PPO training: ours vs stable-baselines3 ---------------------------------------------

PPO_SUITES = ("ppo", "pbt", "sb3")  # training rows: their own table and ratio, not the env ratios
PPO_VIEW = "see-through, 4 frames"


def measure_ppo(num_envs: int, num_steps: int = 16, updates: int = 3, *, task: str = "all", num_epochs: int = 4,
                num_minibatches: int = 4, pool_size: int = 4096, num_devices: int = 1, seed: int = 0,
                network=None, room_counts: tuple[int, ...] | None = None) -> dict:
    """Our PPO (train/ppo.py's `make_update`: the paper's network, SPEC B4 hyperparameters)
    at `num_envs` x `num_steps` samples per update, timed phase by phase: after an untimed
    compile-and-warm-up update, `updates` timed updates of rollout (env steps + inference + bootstrap + GAE), learn (epochs x
    minibatches of Adam steps) and the pool refresh (256 fresh layouts; the training loop
    does it after every update); the record holds each phase's median and
    steps_per_s = samples per update / the sum of the medians. compile_s is the start-up:
    the layout pool, the runner and the compiles of all three phases.

    num_devices > 1 shards envs and minibatches over a mesh as `train` does (needs that
    many devices, e.g. XLA_FLAGS=--xla_force_host_platform_device_count=2 set before jax starts).
    `network` (a NetworkConfig) and `room_counts` are for the smoke test.
    """
    from train.ppo import PPOConfig, make_mesh, make_update

    extra = {} if network is None else {"network": network}
    cfg = PPOConfig(task=task, num_envs=num_envs, num_steps=num_steps, num_epochs=num_epochs,
                    num_minibatches=num_minibatches, pool_size=pool_size, pool_refresh=min(256, pool_size),
                    seed=seed, room_counts=room_counts, **extra)
    mesh = make_mesh(num_devices) if num_devices > 1 else None
    fns = make_update(cfg, mesh)
    t0 = time.perf_counter()
    runner = fns.init_runner(jax.random.key(seed))
    if mesh is not None:
        runner = jax.device_put(runner, fns.shardings(runner))
    rollout = jax.jit(fns.rollout).lower(runner).compile()
    out = jax.block_until_ready(rollout(runner))
    learn = jax.jit(fns.learn).lower(*out[:4]).compile()
    r = jax.block_until_ready(fns.refresh_runner(learn(*out[:4])[0]))
    compile_s = time.perf_counter() - t0
    times: dict[str, list[float]] = {"rollout_s": [], "learn_s": [], "refresh_s": []}
    for _ in range(updates):
        t = time.perf_counter()
        r, traj, adv, ret, _ = jax.block_until_ready(rollout(r))
        times["rollout_s"].append(time.perf_counter() - t)
        t = time.perf_counter()
        r, _ = jax.block_until_ready(learn(r, traj, adv, ret))
        times["learn_s"].append(time.perf_counter() - t)
        t = time.perf_counter()
        r = jax.block_until_ready(fns.refresh_runner(r))
        times["refresh_s"].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    update_s = sum(med.values())
    return dict(steps_per_s=cfg.batch_size / update_s, compile_s=compile_s, median_repeat_s=update_s, repeats=updates,
                scan_steps=num_steps, samples_per_update=cfg.batch_size, minibatch_size=cfg.minibatch_size,
                num_epochs=num_epochs, num_minibatches=num_minibatches, task=task, devices=num_devices,
                rollout_frac=med["rollout_s"] / update_s, **med)


@register("ppo")
def ppo_suite(cfg: BenchConfig) -> list[dict]:
    """Our PPO training env-steps/s and its rollout/learn split, at each of cfg.ppo_envs."""
    try:
        import train.ppo  # noqa: F401
    except ImportError:  # the `train` extra
        return [record("ppo", _ppo_name(task), PPO_VIEW, n, status=SKIPPED) for task, n in _ppo_runs(cfg)]
    want = cfg.ppo_devices
    if want is None:
        want = (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
    if want > len(jax.devices()):
        if jax.default_backend() == "cpu" and not os.environ.get(PPO_CHILD_ENV):
            return _ppo_suite_in_child(cfg, want)
        want = len(jax.devices())
    rows = []
    for task, n in _ppo_runs(cfg):
        n_dev = want if n % want == 0 and (n * cfg.ppo_steps // 4) % want == 0 else 1
        try:
            result = measure_ppo(n, cfg.ppo_steps, cfg.ppo_updates, task=task, pool_size=cfg.ppo_pool_size,
                                 num_devices=n_dev, seed=cfg.seed)
            rows.append(record("ppo", _ppo_name(task, n_dev), PPO_VIEW, n, **result))  # result names its task
        except Exception as err:
            rows.append(record("ppo", _ppo_name(task, n_dev), PPO_VIEW, n, task=task,
                               status=f"error: {type(err).__name__}: {err}"))
        _progress(rows[-1])
    return rows


def measure_population(population: int, num_envs: int, num_steps: int = 16, updates: int = 3, *, task: str = "all",
                       pool_size: int = 256, num_devices: int = 1, seed: int = 0, network=None, room_counts=None,
                       num_epochs: int = 4, num_minibatches: int = 4) -> dict:
    """Env-steps/s summed over a population of `population` PPO agents (train/pbt.py's jitted
    step: every agent's update, vmapped, then every agent's pool refresh), median over
    `updates` timed steps after an untimed compile-and-warm-up one; agents sharded over
    `num_devices`. Per agent: num_envs x num_steps samples, 4 epochs x 4 minibatches.
    `network` and `room_counts` are for the smoke test."""
    from train import distributed, pbt
    from train.ppo import PPOConfig, make_mesh

    extra = {} if network is None else {"network": network}
    agent = PPOConfig(task=task, num_envs=num_envs, num_steps=num_steps, num_epochs=num_epochs,
                      num_minibatches=num_minibatches, pool_size=pool_size, pool_refresh=min(256, pool_size), seed=seed,
                      room_counts=room_counts, **extra)
    pop = pbt.Population(pbt.PBTConfig(agent, population=population), make_mesh(num_devices))
    t0 = time.perf_counter()
    runners = pop.init_runners(jax.random.key(seed))
    hps = distributed.put(pbt.initial_hparams(jax.random.key(seed + 1), population, agent), pop.agent_axis)
    runners, _ = jax.block_until_ready(pop.step(runners, hps))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(updates):
        t = time.perf_counter()
        runners, _ = jax.block_until_ready(pop.step(runners, hps))
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    samples = population * agent.batch_size
    return dict(steps_per_s=samples / med, compile_s=compile_s, median_repeat_s=med, repeats=updates, scan_steps=num_steps,
                samples_per_update=samples, population=population, devices=num_devices, task=task)


def _pbt_name(cfg: BenchConfig, population: int, devices: int) -> str:
    return f"ours: jax PBT, {population} agent{'s' if population > 1 else ''}, {devices} device{'s' if devices > 1 else ''}"


@register("pbt")
def pbt_suite(cfg: BenchConfig) -> list[dict]:
    """Population throughput (env-steps/s summed over the agents) at each of cfg.pbt_populations."""
    try:
        import train.pbt  # noqa: F401
    except ImportError:  # the `train` extra
        return [record("pbt", _pbt_name(cfg, p, 1), PPO_VIEW, cfg.pbt_envs, status=SKIPPED) for p in cfg.pbt_populations]
    want = cfg.ppo_devices
    if want is None:
        want = (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
    if want > len(jax.devices()):
        if jax.default_backend() == "cpu" and not os.environ.get(PPO_CHILD_ENV):
            return _ppo_suite_in_child(cfg, want, suite="pbt")
        want = len(jax.devices())
    runs = [(p, want if p % want == 0 else 1) for p in cfg.pbt_populations]
    if cfg.pbt_single_device and want > 1 and (cfg.pbt_single_device, want) in runs:
        runs.insert(runs.index((cfg.pbt_single_device, want)), (cfg.pbt_single_device, 1))
    rows = []
    for population, n_dev in runs:
        name = _pbt_name(cfg, population, n_dev)
        try:
            result = measure_population(population, cfg.pbt_envs, cfg.ppo_steps, cfg.pbt_updates, task=cfg.ppo_task,
                                        pool_size=min(cfg.ppo_pool_size, 1024), num_devices=n_dev, seed=cfg.seed)
            rows.append(record("pbt", name, PPO_VIEW, cfg.pbt_envs, **result))
        except Exception as err:
            rows.append(record("pbt", name, PPO_VIEW, cfg.pbt_envs, status=f"error: {type(err).__name__}: {err}"))
        _progress(rows[-1])
    return rows


PPO_CHILD_ENV = "JAXGRID_THROUGHPUT_PPO_CHILD"


def _ppo_runs(cfg: BenchConfig) -> list[tuple[str, int]]:
    """(task, env count) of every PPO row: the main task at each count, the extra tasks at the first."""
    return [(cfg.ppo_task, n) for n in cfg.ppo_envs] + [(t, cfg.ppo_envs[0]) for t in cfg.ppo_extra_tasks]


def _ppo_name(task: str, devices: int = 1) -> str:
    return f"ours: jax PPO, task {task}, {devices} device{'s' if devices > 1 else ''}"


def _ppo_suite_in_child(cfg: BenchConfig, devices: int, suite: str = "ppo") -> list[dict]:
    """A training suite in a child process whose jax has `devices` host devices (XLA reads the flag at start)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env[PPO_CHILD_ENV] = "1"  # no grandchild, whatever devices the child gets
    config = json.dumps(dict(dataclasses.asdict(cfg), ppo_devices=devices))
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "ppo.json")
        cmd = [sys.executable, os.path.abspath(__file__), "--ppo-child", out, config, str(os.getpid()), suite]
        proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL)  # its progress lines (stderr) pass through
        if proc.returncode == 0 and os.path.exists(out):
            with open(out) as f:
                return json.load(f)
    status = f"error: the {devices}-device child process exited with {proc.returncode}"
    if suite == "pbt":
        return [record("pbt", _pbt_name(cfg, p, devices), PPO_VIEW, cfg.pbt_envs, status=status) for p in cfg.pbt_populations]
    return [record("ppo", _ppo_name(task, devices), PPO_VIEW, n, status=status) for task, n in _ppo_runs(cfg)]


def _exit_when_orphaned(parent: int) -> None:
    """In the child: end it if the parent dies (e.g. killed by a timeout), rather than run on alone."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _config_from_json(text: str) -> BenchConfig:
    return BenchConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(text).items()})


# The stable-baselines3 baseline: what a user of the original would run. SB3's PPO with the
# original's pipeline (SPEC B1.4: make_vec_env -> VecTransposeImage -> VecFrameStack(4)) on the
# real `minigrid`, a torch copy of train/network.py and the same hyperparameters (SPEC B4).
# KeyCorridorS4R3 is the registered MiniGrid env nearest ours: 10x10, rooms off a corridor, a
# locked door and its key, a "pick up the <colour> ball" mission that fits 32 tokens, the 7x7
# view; max_steps is set to ours (121) so episodes reset as often.
SB3_ENV = "MiniGrid-KeyCorridorS4R3-v0"
SB3_MAX_STEPS = 121
SB3_VIEW = "occluded, 4 frames"
SB3_GRU = {
    "distinct": "GRU per distinct mission",  # as ours: torch.unique over the batch's missions
    "per-sample": "GRU per sample",  # the original's extractor
}


def _sb3_classes():
    """The torch feature extractor and the gymnasium wrapper (imported lazily: optional extra)."""
    import gymnasium as gym
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from torch import nn

    from jaxgrid.missions import MISSION_LENGTH, VOCAB_SIZE, tokenize

    class DictObs(gym.ObservationWrapper):
        """minigrid's obs -> {direction one-hot (4,) uint8, image (7, 7, 3) uint8, mission tokens (32,) uint8}."""

        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Dict({
                "direction": gym.spaces.Box(0, 1, (4,), np.uint8),
                "image": env.observation_space["image"],
                "mission": gym.spaces.Box(0, VOCAB_SIZE - 1, (MISSION_LENGTH,), np.uint8),
            })
            self._tokens: dict[str, np.ndarray] = {}
            self._eye = np.eye(4, dtype=np.uint8)

        def observation(self, obs):
            text = obs["mission"]
            if text not in self._tokens:
                self._tokens[text] = tokenize(text[:MISSION_LENGTH]).astype(np.uint8)
            return {"direction": self._eye[obs["direction"]], "image": obs["image"], "mission": self._tokens[text]}

    class ExecutorExtractor(BaseFeaturesExtractor):
        """train/network.py in torch: image (12, 7, 7) -> conv 2x2 16 -> relu -> maxpool 2 -> conv 32 -> relu
        -> conv 64 -> relu (64); stacked directions (16,) -> linear 16; the newest frame's mission tokens
        -> embedding 32 -> GRU 128 (final state). Features [direction, image, mission] = 208."""

        def __init__(self, observation_space, gru: str = "distinct"):
            super().__init__(observation_space, features_dim=16 + 64 + 128)
            if gru not in SB3_GRU:
                raise ValueError(f"gru must be one of {', '.join(SB3_GRU)}")
            self.distinct = gru == "distinct"
            channels = observation_space["image"].shape[0]
            self.cnn = nn.Sequential(
                nn.Conv2d(channels, 16, 2), nn.ReLU(), nn.MaxPool2d(2),
                nn.Conv2d(16, 32, 2), nn.ReLU(), nn.Conv2d(32, 64, 2), nn.ReLU(), nn.Flatten(),
            )  # fmt: skip
            self.direction = nn.Linear(observation_space["direction"].shape[0], 16)
            self.embed = nn.Embedding(VOCAB_SIZE, 32)
            self.gru = nn.GRU(32, 128, batch_first=True)

        def forward(self, obs):
            tokens = obs["mission"][:, -MISSION_LENGTH:].long()  # frame-stacked: the newest frame is last
            if self.distinct:
                tokens, index = torch.unique(tokens, dim=0, return_inverse=True)
            mission = self.gru(self.embed(tokens))[1][0]
            if self.distinct:
                mission = mission[index]
            return torch.cat([self.direction(obs["direction"]), self.cnn(obs["image"]), mission], dim=1)

    return DictObs, ExecutorExtractor


def make_sb3_ppo(n_envs: int = 16, n_steps: int = 1024, *, gru: str = "distinct", seed: int = 0):
    """SB3 PPO on `SB3_ENV` with the executor network and the original's hyperparameters."""
    import minigrid  # noqa: F401  (registers the envs)
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecTransposeImage
    from torch import nn

    from train.ppo import PPOConfig

    DictObs, ExecutorExtractor = _sb3_classes()
    d = PPOConfig()
    # DummyVecEnv: on 2 cores, 16 subprocesses (SubprocVecEnv) only add IPC
    venv = make_vec_env(SB3_ENV, n_envs=n_envs, seed=seed, wrapper_class=DictObs, vec_env_cls=DummyVecEnv,
                        env_kwargs=dict(max_steps=SB3_MAX_STEPS))
    venv = VecFrameStack(VecTransposeImage(venv), 4, channels_order="first")
    policy_kwargs = dict(features_extractor_class=ExecutorExtractor, features_extractor_kwargs=dict(gru=gru),
                         net_arch=dict(pi=list(d.network.hidden), vf=list(d.network.hidden)), activation_fn=nn.Tanh)
    return PPO("MultiInputPolicy", venv, n_steps=n_steps, batch_size=256, n_epochs=d.num_epochs, gamma=d.gamma,
               gae_lambda=d.gae_lambda, clip_range=d.clip_eps, clip_range_vf=d.clip_vf, ent_coef=d.ent_coef,
               vf_coef=d.vf_coef, max_grad_norm=d.max_grad_norm, learning_rate=d.lr_init, policy_kwargs=policy_kwargs,
               device="cpu", seed=seed, verbose=0)


def measure_sb3(n_envs: int = 16, n_steps: int = 1024, updates: int = 1, repeats: int = 3, *, gru: str = "distinct",
                torch_threads: int | None = 1, seed: int = 0) -> dict:
    """Env-steps/s of SB3's `model.learn(updates x n_envs x n_steps)`, median over `repeats` calls,
    after an untimed start-up (env and model construction and one first update: compile_s).
    rollout_s / learn_s: the median time per update in `collect_rollouts` / `train`."""
    import torch

    threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    try:
        return _measure_sb3(n_envs, n_steps, updates, repeats, gru, seed)
    finally:
        torch.set_num_threads(threads)


def _measure_sb3(n_envs, n_steps, updates, repeats, gru, seed) -> dict:
    import torch

    t0 = time.perf_counter()
    model = make_sb3_ppo(n_envs, n_steps, gru=gru, seed=seed)
    phase = {"rollout_s": 0.0, "learn_s": 0.0}

    def timed(name, fn):
        def run(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                phase[name] += time.perf_counter() - t
        return run

    model.collect_rollouts = timed("rollout_s", model.collect_rollouts)  # learn() calls these per update
    model.train = timed("learn_s", model.train)
    samples = n_envs * n_steps
    model.learn(samples)  # start-up: first rollout and update, untimed
    compile_s = time.perf_counter() - t0
    times, per_phase = [], {k: [] for k in phase}
    for _ in range(repeats):
        for k in phase:
            phase[k] = 0.0
        t = time.perf_counter()
        model.learn(updates * samples, reset_num_timesteps=False)
        times.append(time.perf_counter() - t)
        for k in phase:
            per_phase[k].append(phase[k] / updates)
    model.env.close()
    median_s = statistics.median(times)
    med = {k: statistics.median(v) for k, v in per_phase.items()}
    return dict(steps_per_s=updates * samples / median_s, best_steps_per_s=updates * samples / min(times),
                compile_s=compile_s, median_repeat_s=median_s, repeats=repeats, scan_steps=n_steps,
                samples_per_update=samples, minibatch_size=256, num_epochs=model.n_epochs,
                num_minibatches=samples // 256, gru=gru, torch_threads=torch.get_num_threads(),
                rollout_frac=med["rollout_s"] / max(med["rollout_s"] + med["learn_s"], 1e-12), **med)


@register("sb3")
def sb3_suite(cfg: BenchConfig) -> list[dict]:
    """stable-baselines3 PPO on the original minigrid, one row per mission-GRU variant."""
    def name(gru):
        return f"SB3 PPO, torch, {SB3_GRU[gru]} ({SB3_ENV.removeprefix('MiniGrid-').removesuffix('-v0')})"

    try:
        import minigrid  # noqa: F401
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401

        import train.ppo  # noqa: F401
    except ImportError as err:
        print(f"note: the SB3 baseline is skipped ({err.name} is not installed: pip install -e '.[sb3]')",
              file=sys.stderr, flush=True)
        return [record("sb3", name(g), SB3_VIEW, cfg.sb3_envs, status=SKIPPED) for g in cfg.sb3_variants]
    rows = []
    for gru in cfg.sb3_variants:
        try:
            result = measure_sb3(cfg.sb3_envs, cfg.sb3_n_steps, cfg.sb3_updates, cfg.sb3_repeats, gru=gru,
                                 torch_threads=cfg.sb3_torch_threads, seed=cfg.seed)
            rows.append(record("sb3", name(gru), SB3_VIEW, cfg.sb3_envs, **result))
        except Exception as err:
            rows.append(record("sb3", name(gru), SB3_VIEW, cfg.sb3_envs, status=f"error: {type(err).__name__}: {err}"))
        _progress(rows[-1])
    return rows


# --- ratios, table, header -------------------------------------------------------------


def add_ratios(rows: list[dict]) -> list[dict]:
    """ratio_vs_navix_doorkey8x8: steps/s over navix DoorKey-8x8's at the same n_envs;
    ratio_vs_minigrid: over python minigrid DoorKey-8x8's (one env)."""
    navix_ref = {r["n_envs"]: r["steps_per_s"] for r in rows if r["env"] == NAVIX_REFERENCE and r["steps_per_s"]}
    minigrid_ref = next((r["steps_per_s"] for r in rows if r["env"] == MINIGRID_REFERENCE and r["steps_per_s"]), None)
    for r in rows:
        sps = r["steps_per_s"]
        nav = navix_ref.get(r["n_envs"])
        env_row = r["suite"] not in PPO_SUITES
        r["ratio_vs_navix_doorkey8x8"] = sps / nav if sps and nav and env_row else None
        r["ratio_vs_minigrid"] = sps / minigrid_ref if sps and minigrid_ref and env_row else None
    # training rows: env-steps/s over SB3's (the first SB3 row measured, the stronger variant)
    sb3_ref = next((r["steps_per_s"] for r in rows if r["suite"] == "sb3" and r["steps_per_s"]), None)
    for r in rows:
        if r["suite"] in PPO_SUITES:
            r["ratio_vs_sb3"] = r["steps_per_s"] / sb3_ref if r["steps_per_s"] and sb3_ref else None
    return rows


def _fmt(value, spec: str, missing: str = "-") -> str:
    return missing if value is None else format(value, spec)


COLUMNS = (("env", 36), ("view", 26), ("n_envs", 6), ("steps/s", 12), ("x navix DK8", 11), ("x minigrid", 10),
           ("compile s", 9))


def format_row(r: dict) -> str:
    if r["status"] != "ok":
        cells = (r["env"], r["view"], str(r["n_envs"]), r["status"])
        return f"{cells[0]:<36} {cells[1]:<26} {cells[2]:>6} {cells[3]}"
    cells = (r["env"], r["view"], str(r["n_envs"]), _fmt(r["steps_per_s"], ",.0f"),
             _fmt(r["ratio_vs_navix_doorkey8x8"], ".2f"), _fmt(r["ratio_vs_minigrid"], ",.0f"),
             _fmt(r["compile_s"], ".1f"))
    return " ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, (_, w)) in enumerate(zip(cells, COLUMNS)))


def format_table(rows: list[dict]) -> str:
    head = " ".join(name.ljust(w) if i < 2 else name.rjust(w) for i, (name, w) in enumerate(COLUMNS))
    return "\n".join([head, "-" * len(head)] + [format_row(r) for r in rows])


TRAIN_COLUMNS = (("trainer", 62), ("envs x steps", 12), ("env-steps/s", 11), ("rollout s", 9), ("learn s", 8),
                 ("rollout %", 9), ("start-up s", 10), ("x sb3", 6))


def format_training_row(r: dict) -> str:
    shape = f"{r['n_envs']} x {r['scan_steps']}" if r.get("scan_steps") else str(r["n_envs"])
    if r["status"] != "ok":
        return f"{r['env']:<62} {shape:>12} {r['status']}"
    rollout_pct = None if r.get("rollout_frac") is None else 100 * r["rollout_frac"]
    cells = (r["env"], shape, _fmt(r["steps_per_s"], ",.0f"), _fmt(r.get("rollout_s"), ".2f"),
             _fmt(r.get("learn_s"), ".2f"), _fmt(rollout_pct, ".0f"), _fmt(r["compile_s"], ".0f"),
             _fmt(r.get("ratio_vs_sb3"), ".1f"))
    return " ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, (_, w)) in enumerate(zip(cells, TRAIN_COLUMNS)))


def format_training_table(rows: list[dict]) -> str:
    """PPO training rows: per-update times (median), the share of the rollout, env-steps/s over SB3's."""
    head = " ".join(n.ljust(w) if i == 0 else n.rjust(w) for i, (n, w) in enumerate(TRAIN_COLUMNS))
    return "\n".join([head, "-" * len(head)] + [format_training_row(r) for r in rows])


def training_summary(rows: list[dict]) -> str | None:
    """One line: ours (the first PPO row) over each SB3 row."""
    ours = next((r for r in rows if r["suite"] == "ppo" and r["steps_per_s"]), None)
    sb3 = [r for r in rows if r["suite"] == "sb3" and r["steps_per_s"]]
    if ours is None or not sb3:
        return None
    parts = [f"{ours['steps_per_s'] / r['steps_per_s']:.1f}x SB3 with the {SB3_GRU.get(r.get('gru'), '?')}"
             for r in sb3]
    return (f"PPO training env-steps/s, ours ({ours['n_envs']} envs x {ours['scan_steps']} steps) / SB3 "
            f"({sb3[0]['n_envs']} envs x {sb3[0]['scan_steps']} steps): " + "; ".join(parts))


def _version(module: str) -> str:
    try:
        from importlib.metadata import version
        return version(module)
    except Exception:
        return "not installed"


def _load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def environment_info() -> dict:
    return dict(jax_version=jax.__version__, devices=[repr(d) for d in jax.devices()], python=platform.python_version(),
                machine=platform.machine(), cpu_count=os.cpu_count(), navix_version=_version("navix"),
                minigrid_version=_version("minigrid"), load_average_1min_start=_load_average())


def _progress(row: dict) -> None:
    sps = _fmt(row["steps_per_s"], ",.0f", row["status"])
    print(f"  .. {row['env']} [{row['view']}] n={row['n_envs']}: {sps} steps/s", file=sys.stderr, flush=True)


# --- CLI -------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer steps and repeats, no 1024 batch (a few minutes)")
    p.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)  # tiny config for the test
    p.add_argument("--json", metavar="PATH", help="write one JSON record per row")
    p.add_argument("--only", nargs="+", choices=sorted(SUITES), help="run only these suites")
    p.add_argument("--batch-sizes", type=int, nargs="+", help="override the batch sizes")
    p.add_argument("--repeats", type=int, help="override the number of timed repeats")
    return p.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    cfg = SMOKE if args.smoke else QUICK if args.quick else FULL
    if args.batch_sizes:
        cfg = dataclasses.replace(cfg, batch_sizes=tuple(args.batch_sizes))
    if args.repeats:
        cfg = dataclasses.replace(cfg, repeats=args.repeats, python_repeats=args.repeats)
    return cfg


def main(argv=None) -> list[dict]:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--ppo-child"]:  # internal: the ppo suite on more host devices (`_ppo_suite_in_child`)
        threading.Thread(target=_exit_when_orphaned, args=(int(argv[3]),), daemon=True).start()
        rows = SUITES[argv[4] if len(argv) > 4 else "ppo"](_config_from_json(argv[2]))
        with open(argv[1], "w") as f:
            json.dump(rows, f)
        return rows
    args = parse_args(argv)
    cfg = config_from_args(args)
    info = environment_info()
    mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    print(f"env throughput ({mode}): jax {info['jax_version']} on {', '.join(info['devices'])}; "
          f"{info['cpu_count']} CPUs; navix {info['navix_version']}; minigrid {info['minigrid_version']}")
    print(f"median of {cfg.repeats} repeats of a jitted scan of ~{cfg.steps_per_repeat:,} env steps "
          f"(scan length {cfg.min_scan}-{cfg.max_scan}); random actions; auto-reset included; "
          f"jaxgrid pool {cfg.pool_size} layouts, generated before timing", flush=True)
    load = info["load_average_1min_start"]
    if load is not None and load > 0.5 * (os.cpu_count() or 1):
        print(f"warning: 1-min load average {load:.1f} on {os.cpu_count()} CPUs: other work shares the machine, "
              f"timings will be low and noisy", flush=True)
    t0 = time.perf_counter()
    names = args.only or DEFAULT_SUITES
    # the env table first, then the training suites (the slow ones): a run cut short still shows the env rows
    env_rows = [row for name in names if name not in PPO_SUITES for row in SUITES[name](cfg)]
    if env_rows:
        print(format_table(add_ratios(env_rows)), flush=True)
    train_rows = [row for name in names if name in PPO_SUITES for row in SUITES[name](cfg)]
    rows = add_ratios(env_rows + train_rows)
    if train_rows:
        print(("\n" if env_rows else "") + "PPO training (4 epochs; SB3: minibatches of 256, ours: 4 per epoch; "
              "times per update, median; start-up = compile or model build + first update, untimed):")
        print(format_training_table(train_rows))
        summary = training_summary(train_rows)
        if summary:
            print(summary)
    wall = time.perf_counter() - t0
    info["load_average_1min_end"] = _load_average()
    print(f"total {wall:.0f} s; 1-min load average at start {_fmt(info['load_average_1min_start'], '.1f')}, "
          f"at end {_fmt(info['load_average_1min_end'], '.1f')}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(info, mode=mode, config=dataclasses.asdict(cfg), wall_s=wall, records=rows), f, indent=1)
        print(f"wrote {len(rows)} records to {args.json}")
    return rows


if __name__ == "__main__":
    main()
