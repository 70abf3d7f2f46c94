"""One PPO run's jitted core, PureJaxRL style: `make_update(cfg, mesh)` -> `PPOFunctions`, whose
`update` is one rollout + GAE + epochs x minibatches, pure and jittable, and whose `refresh`
writes fresh layouts into the pool between updates.

`Runner` is everything an update carries (params, optimiser state, envs, layout pool, key,
episode statistics). With a mesh, env-axis leaves are split over its "data" axis and the rest
is replicated (docs/DESIGN.md, "PPO on a mesh"); `mesh=None` is the unsharded program that
train/pbt.py vmaps over agents. `hp` (a `Hyperparams`, default the config's) may be traced.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxgrid import wrappers as W
from train import distributed, start_states
from train.network import ActorCritic, init_params
from train.ppo_algorithm import gae, learning_rate, make_optimizer, normalize_advantages, ppo_loss, shuffled_indices
from train.ppo_config import Hyperparams, PPOConfig, task_mission_ids
from train.recurrent_core import next_memory

RECENT = 100  # episodes in the running mean of the progress line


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
    memory: object = ()  # (num_envs, core) the recurrent core's memory entering the next step; () without a core
    teacher_memory: object = ()  # (num_envs, ...) what an imitation teacher has seen (train/imitate.py); () in PPO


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
    memory: object = ()  # (num_envs, core) the core's memory entering this step; () without a core


def runner_shardings(runner: Runner, mesh: Mesh) -> Runner:
    """Env-axis leaves split over the mesh's "data" axis; everything else replicated."""
    data, rep = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    env_axis = {"env", "ep_return", "ep_length", "memory", "teacher_memory"}
    return Runner(
        **{
            f.name: jax.tree.map(lambda _: data if f.name in env_axis else rep, getattr(runner, f.name))
            for f in dataclasses.fields(Runner)
        }
    )


def runner_state(runner: Runner) -> dict:
    """Every field but params and opt_state as nested dicts of arrays, the PRNG key as its raw
    data: what a checkpoint's run_state holds, so that `--resume` continues bit for bit. Leaves
    that are not arrays (e.g. a runner of shardings) pass through unchanged."""
    fields = {f.name: getattr(runner, f.name) for f in dataclasses.fields(Runner) if f.name not in ("params", "opt_state")}
    if isinstance(fields["pool"], W.LayoutPool):  # its history is constant, from the start-state file: not saved
        fields["pool"] = fields["pool"].replace(history=None)
    key = runner.key
    if isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return serialization.to_state_dict(dict(fields, key=key))


def with_runner_state(runner: Runner, state: dict) -> Runner:
    """`runner` with the fields of a `runner_state` tree put back (`runner` gives the structure and
    the static fields, e.g. the pool's fixed rows; the key is rewrapped in the default PRNG impl)."""
    layouts = isinstance(runner.pool, W.LayoutPool)
    fields = {name: serialization.from_state_dict(getattr(runner, name), value) for name, value in state.items()
              if not (layouts and name == "pool")}
    if layouts:  # the pool's history was left out (`runner_state`); runner's is kept
        pool = dict(state["pool"], history=None)  # (checkpoints from before the field have no entry)
        fields["pool"] = serialization.from_state_dict(runner.pool.replace(history=None), pool).replace(
            history=runner.pool.history)
    return runner.replace(**dict(fields, key=jax.random.wrap_key_data(state["key"])))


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



@dataclasses.dataclass(frozen=True, eq=False)
class UpdateSetup:
    """The static pieces one run's pure functions close over (built once per config and mesh)."""

    cfg: PPOConfig
    mesh: Mesh | None
    model: ActorCritic
    tx: optax.GradientTransformation
    default_hp: Hyperparams
    mission_ids: np.ndarray  # the missions whose GRU embedding a gradient step computes
    starts: tuple | None  # (states, observations[, history]) of the fixed start states, or None

    @classmethod
    def build(cls, cfg: PPOConfig, mesh: Mesh | None) -> UpdateSetup:
        ids, starts = task_mission_ids(cfg.env_params()), None
        if cfg.start_states is not None:  # loaded once per compiled run; their missions join the table
            starts = start_states.load(cfg.start_states, cfg.env_params().see_through_walls)[:2]
            if cfg.start_history:
                starts = (*starts, start_states.load_history(cfg.start_states))
            ids = np.union1d(ids, np.unique(starts[0].mission_id)).astype(np.int32)
        model = ActorCritic(cfg.network)
        return cls(cfg, mesh, model, make_optimizer(cfg), Hyperparams.from_config(cfg), ids, starts)

    @functools.cached_property
    def env_params(self):
        return self.cfg.env_params()

    def constrain(self, x, spec):
        return x if self.mesh is None else jax.lax.with_sharding_constraint(x, NamedSharding(self.mesh, spec))

    def over_devices(self, x):
        """`x` with its leading axis split over the mesh."""
        return self.constrain(x, P("data"))

    @property
    def gru_groups(self) -> int:
        """The mission GRU runs one group of missions per device (docs/DESIGN.md, "PPO on a mesh")."""
        return self.mesh.size if self.mesh is not None and len(self.mission_ids) >= self.mesh.size else 1

    def mission_table(self, params):
        spread = self.over_devices if self.gru_groups > 1 else None
        return self.model.apply(
            {"params": params}, self.mission_ids, self.gru_groups, spread, method=ActorCritic.mission_table
        )


def refresh(s: UpdateSetup, key, pool):
    """Write `pool_refresh` fresh layouts into the pool; -> (key, pool). Called between updates;
    with a mesh each device generates its share of the fresh layouts and the pool stays replicated."""
    key, k_pool = jax.random.split(key)
    split = s.mesh is not None and s.cfg.pool_refresh % s.mesh.size == 0
    return key, W.refresh_pool(k_pool, pool, s.env_params, s.cfg.pool_refresh, s.over_devices if split else None)


def rollout(s: UpdateSetup, runner: Runner, hp: Hyperparams | None = None):
    """num_steps of all envs -> (runner, trajectory (T, N), advantages, returns, stats)."""
    hp = s.default_hp if hp is None else hp
    params, n_envs, core = runner.params, s.cfg.num_envs, s.cfg.network.core
    table = s.mission_table(params)
    vstep = jax.vmap(W.train_step, in_axes=(0, 0, 0, None, None))

    def act(obs, memory):
        """(policy, value, memory_out): memory_out is () without a core."""
        if core:
            return s.model.apply({"params": params}, obs, memory, table, method=ActorCritic.recurrent)
        return (*s.model.apply({"params": params}, obs, table), ())

    def step(carry, _):
        env, ep_return, ep_length, boot, memory, key = carry
        key, k_act, k_env = jax.random.split(key, 3)
        pi, value, memory_out = act(env.obs, memory)
        action = pi.sample(seed=k_act)
        log_prob = pi.log_prob(action)
        env_next, _, reward, terminated, truncated, info = vstep(
            jax.random.split(k_env, n_envs), env, action, s.env_params, runner.pool
        )
        # the final obs of a truncated episode, and the memory it would have been seen with
        boot = keep_final_obs(boot, (info["final_obs"], memory_out), terminated, truncated)
        ep_return = ep_return + reward
        ep_length = ep_length + 1
        tr = Transition(env.obs, action, log_prob, value, reward, terminated, truncated, ep_return, ep_length, memory)
        ended = terminated | truncated
        memory = next_memory(memory_out, ended) if core else ()
        carry = (env_next, jnp.where(ended, 0.0, ep_return), jnp.where(ended, 0, ep_length), boot, memory, key)
        return carry, tr

    key, k_roll = jax.random.split(runner.key)
    carry0 = (runner.env, runner.ep_return, runner.ep_length, (runner.env.obs, runner.memory), runner.memory, k_roll)
    (env, ep_return, ep_length, (boot_obs, boot_memory), memory, _), traj = jax.lax.scan(
        step, carry0, None, s.cfg.num_steps
    )

    if core:
        last_value = act(env.obs, memory)[1]
        boot_value = act(boot_obs, boot_memory)[1]
    else:
        last_value = s.model.apply({"params": params}, env.obs, table, method=ActorCritic.value)
        boot_value = s.model.apply({"params": params}, boot_obs, table, method=ActorCritic.value)
    advantages, returns = gae(
        traj.reward, traj.value, traj.terminated, traj.truncated, boot_value, last_value, hp.gamma, hp.gae_lambda
    )
    runner = runner.replace(env=env, ep_return=ep_return, ep_length=ep_length, key=key, memory=memory)
    runner, stats = _record_episodes(runner, traj)
    return runner, traj, advantages, returns, stats


def keep_final_obs(boot_obs, final_obs, terminated, truncated):
    """`boot_obs` with the final observation of every truncated-not-terminated episode written
    in: what GAE bootstraps from (an env truncates at most once per rollout of <= max_steps steps)."""
    boot = truncated & ~terminated
    return jax.tree.map(
        lambda new, old: jnp.where(boot.reshape((-1,) + (1,) * (new.ndim - 1)), new, old), final_obs, boot_obs
    )


def _record_episodes(runner: Runner, traj: Transition):
    """The rollout's finished episodes into the runner's RECENT buffers -> (runner, stats)."""
    ended = (traj.terminated | traj.truncated).reshape(-1)
    recent_return, count = _push_recent(runner.recent_return, runner.recent_count, traj.episode_return.reshape(-1), ended)
    recent_length, _ = _push_recent(runner.recent_length, runner.recent_count, traj.episode_length.reshape(-1), ended)
    runner = runner.replace(recent_return=recent_return, recent_length=recent_length, recent_count=count)
    stats = dict(
        episodes=ended.sum(),
        mean_return=recent_return.sum() / jnp.maximum(count, 1),
        success=((recent_return > 0) & (jnp.arange(RECENT) >= RECENT - count)).sum() / jnp.maximum(count, 1),
        mean_length=recent_length.sum() / jnp.maximum(count, 1),
    )
    return runner, stats


def _loss(s: UpdateSetup, params, mb, hp):
    obs, action, old_log_prob, old_value, adv, ret = mb
    pi, value = s.model.apply({"params": params}, obs, s.mission_table(params))
    return ppo_loss(pi.log_prob(action), pi.entropy(), value, old_log_prob, old_value, adv, ret, hp)


def _sequence_loss(s: UpdateSetup, params, mb, hp):
    """`_loss` for a network with a core: the minibatch is whole rollouts of some envs (T, b), replayed from
    the memory they started with (backpropagation through the rollout's time steps)."""
    obs, action, old_log_prob, old_value, adv, ret, memory, ended = mb
    pi, value = s.model.apply({"params": params}, obs, memory[0], ended, s.mission_table(params),
                              method=ActorCritic.sequence)  # fmt: skip
    flat = (x.reshape(-1) for x in (old_log_prob, old_value, adv, ret))
    return ppo_loss(pi.log_prob(action.reshape(-1)), pi.entropy(), value, *flat, hp)


def epoch_minibatches(s: UpdateSetup, key, batch):
    """One epoch's shuffled minibatches of `batch`: samples (B, ...) -> (minibatches, B / minibatches, ...), or
    with a recurrent core whole rollouts (T, E, ...) -> (minibatches, T, E / minibatches, ...), a minibatch
    being some envs' every step. The permutation's indices are sharded like the minibatches, so each device
    gathers only its own rows (sharding the gathered output instead gathers all, then slices)."""
    cfg = s.cfg
    if cfg.network.core:
        perm = s.constrain(shuffled_indices(key, cfg.num_envs).reshape(cfg.num_minibatches, -1), P(None, "data"))
        return jax.tree.map(lambda x: s.constrain(jnp.moveaxis(x[:, perm], 1, 0), P(None, None, "data")), batch)
    perm = shuffled_indices(key, cfg.batch_size).reshape(cfg.num_minibatches, cfg.minibatch_size)
    perm = s.constrain(perm, P(None, "data"))
    return jax.tree.map(lambda x: s.constrain(x[perm], P(None, "data")), batch)


def learn(s: UpdateSetup, runner: Runner, traj: Transition, advantages, returns, hp: Hyperparams | None = None):
    """num_epochs x num_minibatches Adam steps on the flattened rollout -> (runner, metrics).
    With a recurrent core the minibatches are envs, each with its whole rollout (`_sequence_loss`)."""
    cfg = s.cfg
    hp = s.default_hp if hp is None else hp
    tx = s.tx if hp is s.default_hp else make_optimizer(cfg, hp)
    core = cfg.network.core
    batch = (traj.obs, traj.action, traj.log_prob, traj.value, advantages, returns)
    if core:
        batch = batch + (traj.memory, traj.terminated | traj.truncated)
    else:
        batch = jax.tree.map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), batch)
    loss = functools.partial(_sequence_loss if core else _loss, s)

    def minibatch_step(carry, mb):
        params, opt_state = carry
        (total, aux), grads = jax.value_and_grad(loss, has_aux=True)(params, mb, hp)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return (params, opt_state), dict(aux, total_loss=total, grad_norm=optax.global_norm(grads))

    # the shuffle mixes all envs, so every device needs the whole rollout (one all-gather per update)
    batch = jax.tree.map(lambda x: s.constrain(x, P()), batch)

    def epoch(carry, key):
        mbs = epoch_minibatches(s, key, batch)
        # every minibatch's advantages normalised here, not in the loss: see normalize_advantages
        adv = mbs[4].reshape(cfg.num_minibatches, -1)
        mbs = mbs[:4] + (normalize_advantages(adv, hp).reshape(mbs[4].shape),) + mbs[5:]
        return jax.lax.scan(minibatch_step, carry, mbs)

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


def update(s: UpdateSetup, runner: Runner, hp: Hyperparams | None = None):
    """rollout, GAE, epochs x minibatches; the pool refresh is `refresh`, called between updates."""
    runner, traj, advantages, returns, stats = rollout(s, runner, hp)
    runner, metrics = learn(s, runner, traj, advantages, returns, hp)
    return runner, dict(metrics, **stats)


@functools.lru_cache(maxsize=8)
def make_update(cfg: PPOConfig, mesh: Mesh | None = None) -> PPOFunctions:
    """The run's functions (see `PPOFunctions`); cached per (config, mesh)."""
    return PPOFunctions(UpdateSetup.build(cfg, mesh))


class PPOFunctions:
    """The pure pieces of one run's algorithm, and their jitted forms (compiled once per process
    for a given config and mesh: `make_update` is cached, so repeated `train` calls reuse them).

    update(runner, hp=None) -> (runner, metrics): one rollout + learning phase, pure; `hp`
        (Hyperparams, default the config's) may be traced, e.g. vmapped over a population.
    rollout(runner, hp=None), learn(runner, traj, advantages, returns, hp=None): its two phases.
    refresh(key, pool) -> (key, pool): fresh layouts into the pool, pure.
    init_runner(key, params=None, opt_state=None, update=0) -> Runner (host side); abstract_runner() its shapes.
    run_updates(runner, n) -> (runner, metrics stacked (n,)): `n` updates as one jitted scan.
    refresh_runner(runner) -> runner: the jitted refresh (the host loop calls it after each update;
        kept out of `run_updates` so that the layout generator is compiled once, not per `n`).
    """

    def __init__(self, setup: UpdateSetup):
        self.setup, self.cfg, self.mesh = setup, setup.cfg, setup.mesh
        self.mission_ids = setup.mission_ids
        self.rollout = functools.partial(rollout, setup)
        self.learn = functools.partial(learn, setup)
        self.update = functools.partial(update, setup)
        self.refresh = functools.partial(refresh, setup)
        self._jitted: dict = {}

    def init_runner(self, key, params=None, opt_state=None, update=0) -> Runner:
        """A runner with a full pool of fresh layouts and every env at an episode start (host side)."""
        cfg, s = self.cfg, self.setup
        k_params, k_env, k_run = jax.random.split(key, 3)
        if params is None:
            params = init_params(k_params, cfg.network)[1]
        if opt_state is None:
            opt_state = s.tx.init(params)
        # the pool is filled by the same jitted `refresh` the host loop calls between updates,
        # so the layout generator is compiled once per run
        shapes = jax.eval_shape(lambda k: W.make_pool(k, s.env_params, cfg.pool_size), k_run)
        pool = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        if s.starts is not None:
            pool = W.with_fixed_rows(pool, *s.starts[:2], cfg.start_fraction, *s.starts[2:])
        if self.mesh is not None:
            pool, k_run = distributed.put((pool, k_run), NamedSharding(self.mesh, P()))
        for _ in range(-(-cfg.pool_size // cfg.pool_refresh)):
            k_run, pool = self.refresh_jit(k_run, pool)
        env_keys = jax.random.split(k_env, cfg.num_envs)
        if self.mesh is not None:  # next to the pool (with several processes, a jit cannot mix local and global arrays)
            env_keys = distributed.put(env_keys, NamedSharding(self.mesh, P()))
        reset = jax.vmap(functools.partial(W.train_reset, frames=cfg.network.frames), in_axes=(0, None))
        env = self.jitted("train_reset", reset)(env_keys, pool)
        n = cfg.num_envs
        return Runner(
            params=params, opt_state=opt_state, env=env, pool=pool, key=k_run,
            ep_return=jnp.zeros(n, jnp.float32), ep_length=jnp.zeros(n, jnp.int32),
            recent_return=jnp.zeros(RECENT, jnp.float32), recent_length=jnp.zeros(RECENT, jnp.int32),
            recent_count=jnp.int32(0), update=jnp.int32(update),
            memory=jnp.zeros((n, cfg.network.core), jnp.float32) if cfg.network.core else (),
        )  # fmt: skip

    def pool_history(self):
        """The pool's `history` (zero frames on the fresh rows, the file's on the fixed ones), or None: constant, so
        checkpoints leave it out and a resumed runner gets it back from here (`with_pool_history`)."""
        starts = self.setup.starts
        if starts is None or len(starts) < 3:
            return None
        history = W.pool_history(self.cfg.pool_size, starts[2])
        return history if self.mesh is None else distributed.put(history, NamedSharding(self.mesh, P()))

    def with_pool_history(self, runner: Runner) -> Runner:
        """`runner` (restored from a checkpoint) with its pool's constant history put back."""
        return runner.replace(pool=runner.pool.replace(history=self.pool_history()))

    def abstract_runner(self) -> Runner:
        """The runner as ShapeDtypeStructs (traced, no layouts generated): the structure a
        checkpoint's run state restores into."""
        return jax.eval_shape(self.init_runner, jax.random.key(0))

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
        if self.mesh is None:
            return self.jitted("refresh", self.refresh, donate_argnums=1)
        rep = NamedSharding(self.mesh, P())
        return self.jitted("refresh", self.refresh, donate_argnums=1, in_shardings=rep, out_shardings=rep)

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
