"""PPO for the executor, PureJaxRL style: one jitted `update` = rollout + GAE + epochs x minibatches.

    python train/ppo.py --task toggle                       # 20M env steps, SPEC B4 defaults
    python train/ppo.py --task pickup --init-from runs/all  # fine-tune (Table 7)
    python train/ppo.py --task toggle --out runs/t --resume # continue a killed run

The algorithm is SB3's PPO with the original's hyperparameters (SPEC Part B 4): GAE over
the rollout with truncated episodes bootstrapped by gamma * V(final obs); per-minibatch
advantage normalisation; clipped surrogate; value prediction clipped around the old
value with the MSE on the clipped prediction only; entropy bonus; global-norm gradient
clipping; Adam (eps 1e-8) with the learning rate decaying linearly from lr_init to
lr_final over the run (constant within an update, as SB3 does).

What differs, for speed, and why it is sound (see `PPOConfig`): 1024 envs x 16 steps =
16,384 samples per update, exactly the original's 16 envs x 1024 steps; the horizon is
short, but gamma = 0.81 and lambda = 0.945 give an effective GAE horizon of ~4 steps
((gamma lambda)^16 = 0.014), so 16-step segments with a bootstrapped tail lose almost
nothing. Each epoch uses 4 minibatches of 4,096 instead of 64 of 256: on this CPU a
gradient step costs about the same per sample from 1k samples up, but the mission GRU
(all 55 missions for `all`, fwd + bwd ~5 ms over their prefix tree) is paid once per step, so 16 minibatches
measured ~25% slower for `all` and no faster for one-mission tasks; the price is 16
instead of 256 Adam steps per update, which `--minibatches` / `--lr-init` can trade back.

Data parallel: `train` shards envs and minibatches over all devices (a 1-D mesh; params
replicated). Per update the rollout is all-gathered once for the shuffle; each device then
gathers only its own minibatch rows, an epoch's advantage statistics are two all-reduces,
an Adam step is one (the gradients), each device generates its share of the pool's fresh
layouts, and the mission GRU runs one group of the missions per device (network.PrefixForest:
the GRU is a chain of 32 dependent levels, and computed whole on every device it was ~a
quarter of the learning phase on 2 host devices). On a CPU,
XLA_FLAGS=--xla_force_host_platform_device_count=2 gives one device per core, which also lets
XLA's single-threaded fusions run on both cores. Several hosts:
`--coordinator HOST:PORT --num-processes N --process-id I` on every process
(train/distributed.py); the mesh then spans every process's devices.

Hyperparameters that leave the shapes alone (`Hyperparams`: learning rates, gamma, lambda,
clip ranges, loss weights, gradient clip, advantage normalisation) reach the update as an
argument, so train/pbt.py can vmap one update over agents with different values;
`--hparams FILE.json` sets them from a file (e.g. a PBT result).

The host loop (`train`) only logs, writes the CSV and plot, checks for non-finite losses
and checkpoints; `make_update` returns the pure functions it drives.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # `python train/ppo.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train import checkpoint as ckpt
from train import curves, distributed, plan_states
from train.network import ActorCritic, NetworkConfig, init_params

RECENT = 100  # episodes in the running mean of the progress line


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """One training run. Defaults: SPEC Part B 4, except the env count, rollout length and
    minibatch count (ours, for speed; see the module docstring)."""

    task: str = "goto_goal"
    total_steps: int = 20_000_000
    num_envs: int = 1024
    num_steps: int = 16
    num_epochs: int = 4
    num_minibatches: int = 4
    gamma: float = 0.8108071290665859
    gae_lambda: float = 0.9452281119742252
    clip_eps: float = 0.1
    clip_vf: float = 0.08341734780140342
    ent_coef: float = 0.045732238989694494
    vf_coef: float = 0.8177283657817492
    max_grad_norm: float = 0.5215982006116593
    lr_init: float = 3e-4
    lr_final: float = 3e-6
    adam_eps: float = 1e-8
    normalize_advantage: bool = True
    pool_size: int = 4096
    pool_refresh: int = 256  # fresh layouts written into the pool after every update
    seed: int = 42
    room_counts: tuple[int, ...] | None = None  # None = the task's default (2, 3, 4)
    # fixed start states (train/plan_states.py) that this share of the episodes starts from
    start_states: str | None = None
    start_fraction: float = 0.5
    network: NetworkConfig = NetworkConfig()

    def __post_init__(self):
        if self.task not in jaxgrid.TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose one of {', '.join(jaxgrid.TASKS)}")
        for name in ("total_steps", "num_envs", "num_steps", "num_epochs", "num_minibatches", "pool_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(f"num_envs x num_steps = {self.batch_size} is not divisible by {self.num_minibatches} minibatches")
        if self.num_steps > self.env_params().max_steps:
            # GAE's truncation bootstrap keeps one final obs per env per rollout
            raise ValueError(f"num_steps must be <= max_steps ({self.env_params().max_steps}), got {self.num_steps}")
        if not 0 < self.pool_refresh <= self.pool_size:
            raise ValueError(f"pool_refresh must be in 1..pool_size ({self.pool_size}), got {self.pool_refresh}")
        if not 0.0 < self.start_fraction <= 1.0:
            raise ValueError(f"start_fraction must be in (0, 1], got {self.start_fraction}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        return max(1, math.ceil(self.total_steps / self.batch_size))

    def env_params(self) -> jaxgrid.EnvParams:
        overrides = {} if self.room_counts is None else {"room_counts": tuple(self.room_counts)}
        return jaxgrid.params_for_task(self.task, **overrides)

    def replace(self, **changes) -> PPOConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["network"] = self.network.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PPOConfig:
        d = dict(d)
        d["network"] = NetworkConfig.from_dict(d["network"]) if "network" in d else NetworkConfig()
        if d.get("room_counts") is not None:
            d["room_counts"] = tuple(d["room_counts"])
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in fields})


def task_mission_ids(params: jaxgrid.EnvParams) -> np.ndarray:
    """The mission ids a world can produce: the rows of the mission table a gradient step needs."""
    kinds = [KIND_NAMES.index(s) for s in params.subtasks]
    return np.flatnonzero(np.isin(MISSION_KIND, kinds)).astype(np.int32)


@struct.dataclass
class Hyperparams:
    """The PPO hyperparameters that leave the program's shapes alone, so they can differ per
    agent of a vmapped population and change during a run (train/pbt.py). A plain run holds
    Python floats (constants in the compiled update, as if read from the config); a
    population holds one array per field with a leading agent axis."""

    lr_init: Any
    lr_final: Any
    gamma: Any
    gae_lambda: Any
    clip_eps: Any
    clip_vf: Any
    ent_coef: Any
    vf_coef: Any
    max_grad_norm: Any
    normalize_advantage: Any  # bool

    @classmethod
    def from_config(cls, cfg: PPOConfig) -> Hyperparams:
        return cls(**{name: getattr(cfg, name) for name in HYPER_FIELDS})

    def to_dict(self) -> dict:
        return {name: getattr(self, name) for name in HYPER_FIELDS}


HYPER_FIELDS = tuple(f.name for f in dataclasses.fields(Hyperparams))


def _select(flag, if_true, if_false):
    """`jnp.where` for a traced flag; a Python bool picks at trace time (no extra op in a plain run)."""
    if isinstance(flag, (bool, np.bool_)):
        return if_true if flag else if_false
    return jnp.where(flag, if_true, if_false)


def learning_rate(hp, update, num_updates: int):
    """Linear from hp.lr_init (first update) to hp.lr_final (update num_updates - 1); `hp` is
    a Hyperparams or a PPOConfig."""
    frac = jnp.minimum(update / max(num_updates - 1, 1), 1.0)
    return hp.lr_init + (hp.lr_final - hp.lr_init) * frac


def shuffled_indices(key: jax.Array, n: int, rounds: int = 2) -> jax.Array:
    """A random permutation of arange(n) (int32), for the minibatch shuffle.

    `jax.random.permutation` sorts (random key, index) pairs, and XLA:CPU sorts two operands
    with a comparator call per comparison (~8 ms for 16k, per epoch and device). Here each
    index sits in the low bits of one random uint32 and a single-operand sort, a native fast
    path, orders them (~0.9 ms). Equal random high bits keep their index order; each further
    round reshuffles with fresh bits, so a pair keeps a tie's order only if it ties in every
    round (about 2^-36 per pair for n = 16k and two rounds)."""
    bits = max(int(n - 1).bit_length(), 1)
    if bits > 24:  # keep at least 8 random bits per round
        return jax.random.permutation(key, n).astype(jnp.int32)
    low = jnp.uint32((1 << bits) - 1)
    index = jnp.arange(n, dtype=jnp.uint32)
    perm = index
    for k in jax.random.split(key, rounds):
        order = jnp.sort((jax.random.bits(k, (n,), jnp.uint32) & ~low) | index) & low
        perm = perm[order]
    return perm.astype(jnp.int32)


def gae(reward, value, terminated, truncated, boot_value, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over a (T, N) rollout, SB3's recursion.

    A truncated (not terminated) step gets gamma * V(its final obs) added to its reward
    (`boot_value` (N,): an env truncates at most once per rollout of <= max_steps steps);
    every ended step cuts the recursion. `last_value` (N,) is V of the obs after the rollout.
    Returns (advantages, returns = advantages + value), both (T, N).
    """
    boot = truncated & ~terminated
    reward = reward + gamma * jnp.where(boot, boot_value[None], 0.0)
    not_done = 1.0 - (terminated | truncated).astype(jnp.float32)

    def step(carry, x):
        adv, next_value = carry
        r, v, nd = x
        delta = r + gamma * next_value * nd - v
        adv = delta + gamma * lam * nd * adv
        return (adv, v), adv

    _, advantages = jax.lax.scan(step, (jnp.zeros_like(last_value), last_value), (reward, value, not_done), reverse=True)
    return advantages, advantages + value


def normalize_advantages(advantages, hp):
    """SB3's per-minibatch advantage normalisation over the last axis (unbiased std, as torch's),
    or the advantages as they are when hp.normalize_advantage is off.

    `learn` applies it to all of an epoch's minibatches at once, before their Adam steps: with
    the minibatch sharded, its mean and std are all-reduces, so this makes two per epoch
    instead of two in every step (on 2 host CPU devices alone a change within the noise; the
    fewer rendezvous matter where collectives are slow)."""
    mean = advantages.mean(axis=-1, keepdims=True)
    normalized = (advantages - mean) / (advantages.std(axis=-1, ddof=1, keepdims=True) + 1e-8)
    return _select(hp.normalize_advantage, normalized, advantages)


def ppo_loss(log_prob, entropy, value, old_log_prob, old_value, adv, returns, hp):
    """SB3's PPO loss on one minibatch -> (total, terms); `hp` is a Hyperparams or a PPOConfig.

    `adv`: the minibatch's advantages after `normalize_advantages`. Clipped surrogate;
    the value prediction clipped to old_value +- clip_vf with the MSE on the clipped
    prediction only; entropy bonus. total = pg - ent_coef * entropy + vf_coef * v_loss.
    """
    ratio = jnp.exp(log_prob - old_log_prob)
    pg_loss = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - hp.clip_eps, 1 + hp.clip_eps) * adv).mean()
    value_clipped = old_value + jnp.clip(value - old_value, -hp.clip_vf, hp.clip_vf)
    v_loss = jnp.square(returns - value_clipped).mean()
    entropy = entropy.mean()
    total = pg_loss - hp.ent_coef * entropy + hp.vf_coef * v_loss
    terms = dict(
        pg_loss=pg_loss, v_loss=v_loss, entropy=entropy,
        approx_kl=((ratio - 1) - jnp.log(ratio)).mean(),
        clip_frac=(jnp.abs(ratio - 1) > hp.clip_eps).mean(),
    )  # fmt: skip
    return total, terms


def make_optimizer(cfg: PPOConfig, hp: Hyperparams | None = None) -> optax.GradientTransformation:
    """Global-norm clipping + Adam on the linear schedule. With a traced `hp` (one agent of a
    population) it is built inside the update; its state has the same structure for any
    values, so agents can swap optimiser states and a run can resume under new values."""
    hp = Hyperparams.from_config(cfg) if hp is None else hp
    steps_per_update = cfg.num_epochs * cfg.num_minibatches
    schedule = lambda count: learning_rate(hp, count // steps_per_update, cfg.num_updates)  # noqa: E731
    return optax.chain(
        optax.clip_by_global_norm(hp.max_grad_norm),
        optax.adam(learning_rate=schedule, eps=cfg.adam_eps),
    )


# --- state ---------------------------------------------------------------------------


@struct.dataclass
class Runner:
    """Everything the jitted update carries. Leaves with a leading env axis: env, ep_return, ep_length."""

    params: dict
    opt_state: optax.OptState
    env: W.TrainState  # (num_envs,)
    pool: W.LayoutPool
    key: jax.Array
    ep_return: jax.Array  # (num_envs,) float32, running undiscounted return
    ep_length: jax.Array  # (num_envs,) int32
    recent_return: jax.Array  # (RECENT,) returns of the last finished episodes, oldest first
    recent_length: jax.Array  # (RECENT,)
    recent_count: jax.Array  # () how many of the RECENT slots are filled
    update: jax.Array  # () int32, updates done so far


@struct.dataclass
class Transition:
    obs: W.StackedObservation
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    episode_return: jax.Array  # return so far including this step (read where the episode ended)
    episode_length: jax.Array


def runner_shardings(runner: Runner, mesh: Mesh) -> Runner:
    """Env-axis leaves split over the mesh's "data" axis; everything else replicated."""
    data, rep = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    env_axis = {"env", "ep_return", "ep_length"}
    return Runner(
        **{
            f.name: jax.tree.map(lambda _: data if f.name in env_axis else rep, getattr(runner, f.name))
            for f in dataclasses.fields(Runner)
        }
    )


def make_mesh(num_devices: int | None = None) -> Mesh:
    devices = jax.devices()
    if num_devices is not None:
        if not 0 < num_devices <= len(devices):
            raise ValueError(f"asked for {num_devices} devices, {len(devices)} available")
        devices = devices[:num_devices]
    return Mesh(np.array(devices), ("data",))


# --- the jitted core -----------------------------------------------------------------


def _push_recent(buf_vals, buf_count, new_vals, new_mask):
    """Append the masked `new_vals` (in order) to a RECENT-long buffer (oldest first); keep the newest."""
    k = buf_vals.shape[0]
    vals = jnp.concatenate([buf_vals, new_vals])[::-1]
    valid = jnp.concatenate([jnp.arange(k) >= k - buf_count, new_mask])[::-1]
    idx = jnp.nonzero(valid, size=k, fill_value=0)[0]  # newest first
    count = jnp.minimum(valid.sum(), k)
    newest_first = jnp.where(jnp.arange(k) < count, vals[idx], 0)
    return newest_first[::-1], count


@functools.lru_cache(maxsize=8)
def make_update(cfg: PPOConfig, mesh: Mesh | None = None) -> PPOFunctions:
    """The run's functions (see `PPOFunctions`); cached per (config, mesh)."""
    env_params = cfg.env_params()
    model = ActorCritic(cfg.network)
    tx = make_optimizer(cfg)
    default_hp = Hyperparams.from_config(cfg)
    ids = task_mission_ids(env_params)
    starts = None
    if cfg.start_states is not None:  # loaded once per compiled run; their missions join the table
        starts = plan_states.load(cfg.start_states, env_params.see_through_walls)[:2]
        ids = np.union1d(ids, np.unique(starts[0].mission_id)).astype(np.int32)
    n_envs, n_steps = cfg.num_envs, cfg.num_steps
    vstep = jax.vmap(W.train_step, in_axes=(0, 0, 0, None, None))

    def constrain(x, spec):
        return x if mesh is None else jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))

    def over_devices(x):  # the leading axis split over the mesh
        return constrain(x, P("data"))

    # the mission GRU in one group of missions per device (README, Throughput: computed in full
    # on every device, it was ~a quarter of the learning phase on 2 host devices)
    gru_groups = mesh.size if mesh is not None and len(ids) >= mesh.size else 1

    def mission_table(params):
        spread = over_devices if gru_groups > 1 else None
        return model.apply({"params": params}, ids, gru_groups, spread, method=ActorCritic.mission_table)

    split_refresh = mesh is not None and cfg.pool_refresh % mesh.size == 0

    def refresh(key, pool):
        """Write `pool_refresh` fresh layouts into the pool; -> (key, pool). Called between updates."""
        key, k_pool = jax.random.split(key)
        # each device generates its share of the fresh layouts; the pool stays replicated
        return key, W.refresh_pool(k_pool, pool, env_params, cfg.pool_refresh, over_devices if split_refresh else None)

    def init_runner(key, params=None, opt_state=None, update=0) -> Runner:
        """A runner with a full pool of fresh layouts and every env at an episode start (host side)."""
        k_params, k_env, k_run = jax.random.split(key, 3)
        if params is None:
            params = init_params(k_params, cfg.network)[1]
        if opt_state is None:
            opt_state = tx.init(params)
        # the pool is filled by the same jitted `refresh` the host loop calls between updates,
        # so the layout generator is compiled once per run
        shapes = jax.eval_shape(lambda k: W.make_pool(k, env_params, cfg.pool_size), k_run)
        pool = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        if starts is not None:
            pool = W.with_fixed_rows(pool, *starts, cfg.start_fraction)
        if mesh is not None:
            pool, k_run = distributed.put((pool, k_run), NamedSharding(mesh, P()))
        for _ in range(-(-cfg.pool_size // cfg.pool_refresh)):
            k_run, pool = fns.refresh_jit(k_run, pool)
        env_keys = jax.random.split(k_env, n_envs)
        if mesh is not None:  # next to the pool (with several processes, a jit cannot mix local and global arrays)
            env_keys = distributed.put(env_keys, NamedSharding(mesh, P()))
        env = fns.jitted("train_reset", jax.vmap(W.train_reset, in_axes=(0, None)))(env_keys, pool)
        return Runner(
            params=params, opt_state=opt_state, env=env, pool=pool, key=k_run,
            ep_return=jnp.zeros(n_envs, jnp.float32), ep_length=jnp.zeros(n_envs, jnp.int32),
            recent_return=jnp.zeros(RECENT, jnp.float32), recent_length=jnp.zeros(RECENT, jnp.int32),
            recent_count=jnp.int32(0), update=jnp.int32(update),
        )  # fmt: skip

    def rollout(runner: Runner, hp: Hyperparams | None = None):
        """n_steps of all envs -> (runner, trajectory (T, N), advantages, returns, stats)."""
        hp = default_hp if hp is None else hp
        params = runner.params
        table = mission_table(params)

        def step(carry, _):
            env, ep_return, ep_length, boot_obs, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            pi, value = model.apply({"params": params}, env.obs, table)
            action = pi.sample(seed=k_act)
            log_prob = pi.log_prob(action)
            env_next, _, reward, terminated, truncated, info = vstep(
                jax.random.split(k_env, n_envs), env, action, env_params, runner.pool
            )
            # truncated-not-terminated: keep the final obs to bootstrap from (<= 1 per env per rollout)
            boot = truncated & ~terminated
            boot_obs = jax.tree.map(
                lambda new, old: jnp.where(boot.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                info["final_obs"], boot_obs,
            )
            ep_return = ep_return + reward
            ep_length = ep_length + 1
            tr = Transition(env.obs, action, log_prob, value, reward, terminated, truncated, ep_return, ep_length)
            ended = terminated | truncated
            carry = (env_next, jnp.where(ended, 0.0, ep_return), jnp.where(ended, 0, ep_length), boot_obs, key)
            return carry, tr

        key, k_roll = jax.random.split(runner.key)
        carry0 = (runner.env, runner.ep_return, runner.ep_length, runner.env.obs, k_roll)
        (env, ep_return, ep_length, boot_obs, _), traj = jax.lax.scan(step, carry0, None, n_steps)

        last_value = model.apply({"params": params}, env.obs, table, method=ActorCritic.value)
        boot_value = model.apply({"params": params}, boot_obs, table, method=ActorCritic.value)
        advantages, returns = gae(
            traj.reward, traj.value, traj.terminated, traj.truncated, boot_value, last_value, hp.gamma, hp.gae_lambda
        )

        ended = (traj.terminated | traj.truncated).reshape(-1)
        recent_return, count = _push_recent(
            runner.recent_return, runner.recent_count, traj.episode_return.reshape(-1), ended
        )
        recent_length, _ = _push_recent(
            runner.recent_length, runner.recent_count, traj.episode_length.reshape(-1), ended
        )
        runner = runner.replace(
            env=env, ep_return=ep_return, ep_length=ep_length, key=key,
            recent_return=recent_return, recent_length=recent_length, recent_count=count,
        )  # fmt: skip
        stats = dict(
            episodes=ended.sum(),
            mean_return=recent_return.sum() / jnp.maximum(count, 1),
            success=((recent_return > 0) & (jnp.arange(RECENT) >= RECENT - count)).sum() / jnp.maximum(count, 1),
            mean_length=recent_length.sum() / jnp.maximum(count, 1),
        )
        return runner, traj, advantages, returns, stats

    def loss_fn(params, mb, hp):
        obs, action, old_log_prob, old_value, adv, ret = mb
        pi, value = model.apply({"params": params}, obs, mission_table(params))
        return ppo_loss(pi.log_prob(action), pi.entropy(), value, old_log_prob, old_value, adv, ret, hp)

    def learn(runner: Runner, traj: Transition, advantages, returns, hp: Hyperparams | None = None):
        """num_epochs x num_minibatches Adam steps on the flattened rollout."""
        hp = default_hp if hp is None else hp
        tx_hp = tx if hp is default_hp else make_optimizer(cfg, hp)
        batch = (traj.obs, traj.action, traj.log_prob, traj.value, advantages, returns)
        batch = jax.tree.map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), batch)

        def minibatch_step(carry, mb):
            params, opt_state = carry
            (total, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb, hp)
            updates, opt_state = tx_hp.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            return (params, opt_state), dict(aux, total_loss=total, grad_norm=optax.global_norm(grads))

        # the shuffle mixes all envs, so every device needs the whole rollout (one all-gather per
        # update); with the permutation's indices sharded like the minibatches, each device then
        # gathers only its own rows (sharding the gathered output instead gathers all, then slices)
        batch = jax.tree.map(lambda x: constrain(x, P()), batch)

        def epoch(carry, key):
            perm = constrain(
                shuffled_indices(key, cfg.batch_size).reshape(cfg.num_minibatches, cfg.minibatch_size), P(None, "data")
            )
            obs, action, log_prob, value, adv, ret = jax.tree.map(lambda x: constrain(x[perm], P(None, "data")), batch)
            # every minibatch's advantages normalised here, not in the loss: see normalize_advantages
            minibatches = (obs, action, log_prob, value, normalize_advantages(adv, hp), ret)
            return jax.lax.scan(minibatch_step, carry, minibatches)

        key, k_epochs = jax.random.split(runner.key)
        (params, opt_state), losses = jax.lax.scan(
            epoch, (runner.params, runner.opt_state), jax.random.split(k_epochs, cfg.num_epochs)
        )
        var_ret = returns.var()
        metrics = jax.tree.map(jnp.mean, losses)
        metrics["explained_var"] = jnp.where(var_ret > 0, 1 - (returns - traj.value).var() / var_ret, 0.0)
        metrics["lr"] = learning_rate(hp, runner.update, cfg.num_updates)
        runner = runner.replace(params=params, opt_state=opt_state, key=key, update=runner.update + 1)
        return runner, metrics

    def update(runner: Runner, hp: Hyperparams | None = None):
        """rollout, GAE, epochs x minibatches; the pool refresh is `refresh`, called between updates."""
        runner, traj, advantages, returns, stats = rollout(runner, hp)
        runner, metrics = learn(runner, traj, advantages, returns, hp)
        return runner, dict(metrics, **stats)

    fns = PPOFunctions(cfg, mesh, init_runner, rollout, learn, update, refresh)
    fns.mission_ids = ids  # the missions whose GRU embedding a gradient step computes
    return fns


class PPOFunctions:
    """The pure pieces of one run's algorithm, and their jitted forms (compiled once per process
    for a given config and mesh: `make_update` is cached, so repeated `train` calls reuse them).

    update(runner, hp=None) -> (runner, metrics): one rollout + learning phase, pure; `hp`
        (Hyperparams, default the config's) may be traced, e.g. vmapped over a population.
    refresh(key, pool) -> (key, pool): fresh layouts into the pool, pure.
    run_updates(runner, n) -> (runner, metrics stacked (n,)): `n` updates as one jitted scan.
    refresh_runner(runner) -> runner: the jitted refresh (the host loop calls it after each update;
        kept out of `run_updates` so that the layout generator is compiled once, not per `n`).
    """

    def __init__(self, cfg, mesh, init_runner, rollout, learn, update, refresh):
        self.cfg, self.mesh = cfg, mesh
        self.init_runner, self.rollout, self.learn, self.update, self.refresh = (
            init_runner, rollout, learn, update, refresh
        )  # fmt: skip
        self._jitted: dict = {}

    def abstract_state(self):
        """(params, opt_state) as ShapeDtypeStructs: the structure a checkpoint restores into."""
        params = jax.eval_shape(lambda k: init_params(k, self.cfg.network)[1], jax.random.key(0))
        return params, jax.eval_shape(make_optimizer(self.cfg).init, params)

    def shardings(self, runner: Runner) -> Runner | None:
        return None if self.mesh is None else runner_shardings(runner, self.mesh)

    def jitted(self, name: str, fn, **jit_kwargs):
        """`jax.jit(fn)`, created once per name (so repeated runs in a process reuse the compilation)."""
        if name not in self._jitted:
            self._jitted[name] = jax.jit(fn, **jit_kwargs)
        return self._jitted[name]

    @property
    def refresh_jit(self):
        if "refresh" not in self._jitted:
            if self.mesh is None:
                self._jitted["refresh"] = jax.jit(self.refresh, donate_argnums=1)
            else:
                rep = NamedSharding(self.mesh, P())
                self._jitted["refresh"] = jax.jit(self.refresh, donate_argnums=1, in_shardings=rep, out_shardings=rep)
        return self._jitted["refresh"]

    def refresh_runner(self, runner: Runner) -> Runner:
        key, pool = self.refresh_jit(runner.key, runner.pool)
        return runner.replace(key=key, pool=pool)

    def run_updates(self, runner: Runner, n: int):
        if n not in self._jitted:

            def run(runner):
                return jax.lax.scan(lambda r, _: self.update(r), runner, None, n)

            sh = self.shardings(runner)
            self._jitted[n] = (
                jax.jit(run, donate_argnums=0)
                if sh is None
                else jax.jit(run, donate_argnums=0, in_shardings=(sh,), out_shardings=(sh, None))
            )
        return self._jitted[n](runner)


# --- the host loop -------------------------------------------------------------------


class TrainingDiverged(RuntimeError):
    pass


CSV_FIELDS = (
    "update", "env_steps", "wall_s", "steps_per_s", "lr", "mean_return", "success", "mean_length", "episodes",
    "total_loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac", "grad_norm", "explained_var",
)  # fmt: skip
LOSS_KEYS = ("total_loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac", "grad_norm", "explained_var")


def _check_finite(metrics: dict, first_update: int, cfg: PPOConfig):
    bad = ~np.all([np.isfinite(metrics[k]) for k in LOSS_KEYS], axis=0)
    if bad.any():
        i = int(np.argmax(bad))
        u = first_update + i + 1
        values = ", ".join(f"{k}={metrics[k][i]:.4g}" for k in LOSS_KEYS)
        raise TrainingDiverged(
            f"non-finite loss in update {u} (env steps {(u - 1) * cfg.batch_size:,}-{u * cfg.batch_size:,}): "
            f"{values}; stopped, the last checkpoint is kept"
        )


def plot_curve(csv_path: Path, png_path: Path, title: str):
    """Mean episode reward x 100 and success (last 100 episodes) against env steps, and the losses."""
    col = curves.read_columns(csv_path)
    if col is None:
        return
    steps = col["env_steps"]
    fig, (a, b, c) = curves.new_figure(3, (15, 4))
    a.plot(steps, 100 * col["mean_return"], label="mean reward x100")
    a.plot(steps, 100 * col["success"], label="success %", alpha=0.6)
    a.set_ylim(0, 100)
    a.set_title(f"{title}: last {RECENT} training episodes")
    b.plot(steps, col["entropy"], label="entropy")
    b.plot(steps, col["explained_var"], label="explained variance")
    b.set_title("policy entropy, value fit")
    for k in ("pg_loss", "v_loss", "approx_kl"):
        c.plot(steps, col[k], label=k)
    c.set_title("losses")
    for ax in (a, b, c):
        ax.set_xlabel("env steps")
        ax.legend()
        ax.grid(alpha=0.3)
    curves.save_png(fig, png_path)


def _progress_line(cfg, m, i, env_steps, sps) -> str:
    return (
        f"[{cfg.task}] update {int(m['update'][i])}/{cfg.num_updates} steps {env_steps:,} "
        f"({100 * env_steps / (cfg.num_updates * cfg.batch_size):.1f}%) "
        f"{'compiling' if sps is None else f'{sps:,.0f} steps/s'} | "
        f"return100 {m['mean_return'][i]:.3f} success100 {m['success'][i]:.2f} len {m['mean_length'][i]:.1f} | "
        f"loss {m['total_loss'][i]:.4f} pg {m['pg_loss'][i]:.4f} vf {m['v_loss'][i]:.4f} "
        f"ent {m['entropy'][i]:.3f} kl {m['approx_kl'][i]:.4f} clip {m['clip_frac'][i]:.3f} lr {m['lr'][i]:.2e}"
    )


def _save(out: Path, cfg: PPOConfig, runner: Runner, wall_s: float):
    update = int(runner.update)
    meta = dict(
        update=update, wall_s=wall_s, key=np.asarray(jax.random.key_data(runner.key)).tolist(),
        jax_version=jax.__version__,
    )  # fmt: skip
    config = dict(network=cfg.network.to_dict(), ppo=cfg.to_dict())
    ckpt.save(out / ckpt.CKPT_DIR, update * cfg.batch_size, runner.params, config, meta, opt_state=runner.opt_state)


def _install_sigterm(handler):
    """Set the SIGTERM handler and return the previous one (a no-op off the main thread)."""
    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # signal only works in the main thread
        return None


def train(
    cfg: PPOConfig,
    out: str | os.PathLike,
    resume: bool = False,
    init_from: str | None = None,
    num_devices: int | None = None,
    updates_per_call: int = 1,
    ckpt_minutes: float = 5.0,
    log_seconds: float = 10.0,
    time_limit_s: float | None = None,
    stop_after_updates: int | None = None,
    log=print,
) -> dict:
    """Run (or continue) a training run writing into `out`; returns the last metrics.

    `time_limit_s` / `stop_after_updates` end this call early (with a checkpoint) so that a
    later `resume=True` call continues the run: time-boxed sessions, and the resume test. With several processes (train/distributed.py)
    every process runs this loop; only process 0 logs and writes the CSV and plot."""
    out = Path(out)
    lead = distributed.is_main()  # process 0 writes the files
    if not lead:
        log = lambda *_: None  # noqa: E731
    mesh = make_mesh(num_devices)
    n_dev = mesh.devices.size
    if cfg.num_envs % n_dev or cfg.minibatch_size % n_dev:
        raise ValueError(f"num_envs ({cfg.num_envs}) and the minibatch ({cfg.minibatch_size}) must divide over {n_dev} devices")
    fns = make_update(cfg, mesh)
    init_runner = fns.init_runner
    wall0, start_update = 0.0, 0
    key = jax.random.key(cfg.seed)

    if resume:
        step_dir = ckpt.resume_step_dir(out)
        params_like, opt_like = fns.abstract_state()
        restored = ckpt.load(step_dir, params_like=params_like, opt_state_like=opt_like)
        start_update, wall0 = int(restored.meta["update"]), float(restored.meta.get("wall_s", 0.0))
        key = jax.random.wrap_key_data(jnp.asarray(restored.meta["key"], jnp.uint32))
        # the envs restart on fresh layouts (episodes in flight are not saved: small checkpoints)
        runner = init_runner(jax.random.fold_in(key, start_update), restored.params, restored.opt_state, start_update)
        runner = runner.replace(key=key)
        if lead:
            curves.truncate_rows(out / "curve.csv", "env_steps", int(restored.meta["env_steps"]))
        log(f"[{cfg.task}] resumed from {restored.path} at update {start_update} ({restored.meta['env_steps']:,} env steps)")
    else:
        if ckpt.latest_step_dir(out) is not None:
            raise ckpt.CheckpointError(f"{out} already holds checkpoints; pass --resume to continue it or choose another --out")
        params = None
        if init_from is not None:
            source = ckpt.load(init_from, params_like=fns.abstract_state()[0])
            if NetworkConfig.from_dict(source.config["network"]) != cfg.network:
                raise ckpt.CheckpointError(f"--init-from {source.path}: its network config differs from this run's")
            params = source.params
            log(f"[{cfg.task}] initialised from {source.path} ({source.meta['env_steps']:,} env steps of {source.config['ppo']['task']})")
        runner = init_runner(key, params)
        if lead:
            out.mkdir(parents=True, exist_ok=True)
            (out / "curve.csv").unlink(missing_ok=True)
    if lead:
        out.mkdir(parents=True, exist_ok=True)
        config = dict(ppo=cfg.to_dict(), init_from=init_from, devices=n_dev, processes=jax.process_count())
        (out / "config.json").write_text(json.dumps(config, indent=2))

    runner = distributed.put(runner, fns.shardings(runner))

    def call(n):
        runner_, metrics_ = fns.run_updates(runner, n)
        for _ in range(n):
            runner_ = fns.refresh_runner(runner_)
        return runner_, metrics_

    csv_path = out / "curve.csv"
    new_file = not csv_path.exists()
    csv_file = open(csv_path if lead else os.devnull, "a", newline="")
    writer = csv.DictWriter(csv_file, CSV_FIELDS)
    if new_file and lead:
        writer.writeheader()
    log(
        f"[{cfg.task}] {cfg.num_updates} updates x {cfg.batch_size:,} samples ({cfg.num_envs} envs x {cfg.num_steps} steps), "
        f"{cfg.num_epochs} epochs x {cfg.num_minibatches} minibatches of {cfg.minibatch_size}, {n_dev} device(s), out {out}"
    )
    last_metrics: dict = {}
    t_start = time.perf_counter()
    last_log = last_ckpt = t_start
    done_updates, timed_steps, timed_s = start_update, 0, 0.0
    stop_at = cfg.num_updates if stop_after_updates is None else min(cfg.num_updates, start_update + stop_after_updates)
    # SIGTERM (a `kill`, a scheduler's preemption) ends the run after the current update with a
    # checkpoint, like the time limit; restored on the way out
    stop_requested = []
    previous_handler = _install_sigterm(lambda *_: stop_requested.append(True))
    try:
        while done_updates < stop_at:
            if time_limit_s is not None and time.perf_counter() - t_start >= time_limit_s:
                log(f"[{cfg.task}] time limit reached after {done_updates - start_update} updates")
                break
            if stop_requested:
                log(f"[{cfg.task}] SIGTERM: stopping after {done_updates - start_update} updates")
                break
            n = min(updates_per_call, stop_at - done_updates)
            t0 = time.perf_counter()
            runner, metrics = call(n)
            metrics = distributed.fetch(metrics)
            dt = time.perf_counter() - t0
            _check_finite(metrics, done_updates, cfg)
            if done_updates > start_update:  # the first call includes compilation
                timed_steps, timed_s = timed_steps + n * cfg.batch_size, timed_s + dt
            sps = timed_steps / timed_s if timed_s > 0 else None  # the first call includes compilation
            now = time.perf_counter()
            metrics["update"] = np.arange(done_updates + 1, done_updates + n + 1)
            for i in range(n):
                u = done_updates + i + 1
                row = {k: float(metrics[k][i]) for k in CSV_FIELDS if k in metrics}
                row.update(update=u, env_steps=u * cfg.batch_size, wall_s=round(wall0 + now - t_start, 2),
                           steps_per_s=round(sps if sps is not None else n * cfg.batch_size / dt))
                writer.writerow(row)
            csv_file.flush()
            done_updates += n
            if now - last_log >= log_seconds or done_updates == stop_at or done_updates == start_update + n:
                log(_progress_line(cfg, metrics, n - 1, done_updates * cfg.batch_size, sps))
                last_log = now
            if now - last_ckpt >= 60 * ckpt_minutes and done_updates < stop_at:
                _save(out, cfg, runner, wall0 + now - t_start)
                if lead:
                    plot_curve(csv_path, out / "curve.png", cfg.task)
                last_ckpt = time.perf_counter()
            last_metrics = {k: float(v[-1]) for k, v in metrics.items()}
    finally:
        csv_file.close()
        if previous_handler is not None:
            _install_sigterm(previous_handler)
    wall = wall0 + time.perf_counter() - t_start
    if done_updates > start_update or not resume:
        _save(out, cfg, runner, wall)
    if lead:
        plot_curve(csv_path, out / "curve.png", cfg.task)
    last_metrics.update(env_steps=done_updates * cfg.batch_size, wall_s=wall, steps_per_s=timed_steps / timed_s if timed_s else float("nan"))
    status = "done" if done_updates >= cfg.num_updates else f"stopped at update {done_updates}/{cfg.num_updates} (--resume continues)"
    log(f"[{cfg.task}] {status}: {done_updates * cfg.batch_size:,} env steps, {wall:.0f} s in all; checkpoint {out / ckpt.CKPT_DIR}")
    return last_metrics


# --- CLI -----------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    d = PPOConfig()
    p = argparse.ArgumentParser(prog="train/ppo.py", description="Train a jaxgrid executor with PPO.")
    p.add_argument("--task", required=True, choices=jaxgrid.TASKS)
    p.add_argument("--steps", type=int, default=None, help=f"total env steps (default {d.total_steps:,}; on --resume: the saved run's)")
    p.add_argument("--init-from", default=None, metavar="CKPT", help="start from these parameters (fine-tuning)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--out", default=None, help="run directory (default runs/<task>-s<seed>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint, with its saved config; only --steps may "
                        "change (a longer run: the lr schedule is recomputed over the new total)")
    p.add_argument("--lr-init", type=float, default=d.lr_init)
    p.add_argument("--lr-final", type=float, default=d.lr_final)
    p.add_argument("--num-envs", type=int, default=d.num_envs)
    p.add_argument("--num-steps", type=int, default=d.num_steps, help="rollout length per env")
    p.add_argument("--epochs", type=int, default=d.num_epochs)
    p.add_argument("--minibatches", type=int, default=d.num_minibatches)
    p.add_argument("--ent-coef", type=float, default=d.ent_coef)
    p.add_argument("--hparams", default=None, metavar="JSON",
                   help="a JSON object of hyperparameters overriding the defaults, e.g. the best_hparams.json "
                        f"train/pbt.py writes; keys: {', '.join(HYPER_FIELDS)}")
    p.add_argument("--rooms", default=None, help="room counts to draw from, e.g. 1 or 2,3,4 (default: the task's)")
    p.add_argument("--pool-size", type=int, default=d.pool_size)
    p.add_argument("--start-states", default=None, metavar="FILE",
                   help="also start episodes from these fixed states (train/plan_states.py: complex-mission subtask hand-overs)")
    p.add_argument("--start-fraction", type=float, default=d.start_fraction,
                   help=f"share of the episodes that start from --start-states (default {d.start_fraction})")
    p.add_argument("--devices", type=int, default=None, help="data-parallel over the first N devices (default all)")
    p.add_argument("--updates-per-call", type=int, default=1)
    p.add_argument("--ckpt-minutes", type=float, default=5.0)
    p.add_argument("--log-seconds", type=float, default=10.0)
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                   help="checkpoint and stop after this long (continue later with --resume)")
    distributed.add_cli_args(p)
    return p.parse_args(argv)


def read_hparams(path: str | os.PathLike) -> dict:
    """Hyperparams fields from a JSON file, with a clear error for a bad file or an unknown key."""
    try:
        values = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--hparams {path}: cannot read a JSON object ({e})") from None
    if not isinstance(values, dict):
        raise ValueError(f"--hparams {path}: expected a JSON object of hyperparameters")
    unknown = sorted(set(values) - set(HYPER_FIELDS))
    if unknown:
        raise ValueError(f"--hparams {path}: unknown hyperparameters {unknown}; known: {', '.join(HYPER_FIELDS)}")
    return {k: bool(v) if k == "normalize_advantage" else float(v) for k, v in values.items()}


def config_from_args(args) -> PPOConfig:
    rooms = None if args.rooms is None else tuple(int(r) for r in args.rooms.split(","))
    overrides = {} if args.hparams is None else read_hparams(args.hparams)
    return PPOConfig(**{**dict(
        task=args.task, total_steps=args.steps or PPOConfig.total_steps, num_envs=args.num_envs,
        num_steps=args.num_steps, num_epochs=args.epochs, num_minibatches=args.minibatches,
        lr_init=args.lr_init, lr_final=args.lr_final, ent_coef=args.ent_coef, seed=args.seed,
        room_counts=rooms, pool_size=args.pool_size, pool_refresh=min(PPOConfig.pool_refresh, args.pool_size),
        start_states=args.start_states, start_fraction=args.start_fraction,
    ), **overrides})  # fmt: skip


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out or f"runs/{args.task}-s{args.seed}")
    try:
        distributed.initialize_from_args(args)
        if args.resume:
            step_dir = ckpt.resume_step_dir(out)
            saved = ckpt.load(step_dir)
            cfg = PPOConfig.from_dict(saved.config["ppo"])
            if cfg.task != args.task:
                raise ValueError(f"--resume: {out} is a {cfg.task!r} run, not {args.task!r}")
            if args.steps is not None:
                cfg = cfg.replace(total_steps=args.steps)
        else:
            cfg = config_from_args(args)
        train(
            cfg, out, resume=args.resume, init_from=args.init_from, num_devices=args.devices,
            updates_per_call=args.updates_per_call, ckpt_minutes=args.ckpt_minutes, log_seconds=args.log_seconds,
            time_limit_s=None if args.time_limit is None else 60 * args.time_limit,
        )  # fmt: skip
    except (ckpt.CheckpointError, TrainingDiverged, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1 if isinstance(e, TrainingDiverged) else 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
