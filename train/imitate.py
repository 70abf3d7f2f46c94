"""Imitation of the BFS oracle by the executor network: online DAgger from a privileged teacher.

    python train/imitate.py --task all --steps 30000000                  # subtask worlds, from random init
    python train/imitate.py --task all --start-states runs/starts.npz    # plus complex-mission hand-overs
    python train/ppo.py --task all --init-from runs/imitate-all-s42 --ent-coef 0 ...  # then PPO fine-tuning

`train/oracle.py` plans shortest paths on the full state; the network sees only its 7x7 frame
stack. Every update, the envs are stepped by a mixture of the two (the oracle's action with
probability `oracle_prob`, decaying linearly to 0 over the first `oracle_decay` of the run,
else the learner's own, greedy by default: the behaviour that is evaluated), and every visited
state is labelled with the oracle's action and its set of equally short actions (`--teacher
explorer`: train/explorer.py's expert on the cells of the stack's views, as many as the network has
frames; `--teacher explorer-all`: on every view since the episode began, what a network with a recurrent
core (`--network-core`) can remember; its memory starts afresh at every episode, carried across rollouts
in `Runner.teacher_memory`). With a core the learner replays whole rollouts, as PPO does. The learner
is then trained on that batch for `num_epochs` x `num_minibatches` Adam steps of cross-entropy
to the label (smoothed by `label_smoothing`), or with `--target shortest` of -log the
probability of the set, so the data always comes from the learner's current state distribution
(DAgger's aggregation replaced by always-fresh on-policy batches). `--label-where target-seen`
keeps the policy loss to the states whose frame stack shows the target, where the oracle's way
can mostly be read off what the learner sees; elsewhere the learner keeps its own search. The
critic regresses the batch's GAE returns (`vf_coef`), so a PPO fine-tune starts from a fitted value function.
Why one-hot labels with smoothing, and what imitation of a full-state teacher cannot give:
docs/DESIGN.md, "Imitating the oracle".

Everything else (the pool of layouts, `--start-states` hand-over starts, sharding over
devices, checkpoints, `--resume`, signals, CSV and plot) is PPO's: `ImitateConfig` extends
`PPOConfig` (its PPO-only fields, the clip ranges and entropy bonus, are unused) and the host
loop is train/update_loop.py's.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/imitate.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import PartitionSpec as P

from jaxgrid import wrappers as W
from jaxgrid.observation import target_in_frames
from train import curves, update_loop
from train.cli import config_field
from train.explorer import explorer_decision, initial_memory, remember
from train.network import ActorCritic
from train.oracle import oracle_decision
from train.ppo_algorithm import gae, learning_rate
from train.ppo_config import PPOConfig
from train.ppo_update import PPOFunctions, Runner, UpdateSetup, _record_episodes, epoch_minibatches, keep_final_obs
from train.recurrent_core import next_memory


TEACHERS = ("oracle", "explorer", "explorer-all")


@dataclasses.dataclass(frozen=True)
class ImitateConfig(PPOConfig):
    """One imitation run: PPOConfig's world, batch shape, optimiser and network, plus the mixture and the loss."""

    oracle_prob: float = config_field(0.5, "probability that the oracle's action is executed at the start")
    oracle_decay: float = config_field(0.3, "share of the run over which that probability decays linearly to 0")
    learner_greedy: bool = config_field(True, "the learner acts by its argmax (else it samples)")
    target: str = config_field("oracle", "what the learner imitates: the oracle's one action (cross-entropy, smoothed) "
                               "or the set of its equally short actions (-log of their total probability)",
                               choices=("oracle", "shortest"))  # fmt: skip
    teacher: str = config_field("oracle", "who labels: the BFS oracle on the full state, train/explorer.py's expert on "
                                "the cells of the frame stack's views (it sees what the learner sees), or on every view "
                                "since the episode began (explorer-all: what a learner with a recurrent core can remember)",
                                choices=TEACHERS)  # fmt: skip
    label_where: str = config_field("all", "which states the policy imitates on: all of them, or only those whose frame "
                                    "stack shows the mission's target, where the way can be read off what the learner "
                                    "sees (the critic still regresses every state)",
                                    choices=("all", "target-seen"))  # fmt: skip
    label_smoothing: float = config_field(0.02, "label smoothing of the oracle's one-hot action (target oracle)")
    vf_coef: float = config_field(0.5, "weight of the critic's regression on the GAE returns")
    num_epochs: int = config_field(16, "epochs over each batch: labels are dear (the oracle), Adam steps cheap",
                             aliases=("--epochs",))  # fmt: skip
    lr_init: float = config_field(3e-3, "Adam learning rate at the first update (linear decay)")
    lr_final: float = config_field(3e-4, "learning rate at the last update")

    def __post_init__(self):
        super().__post_init__()
        for name in ("oracle_prob", "label_smoothing"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.target not in ("oracle", "shortest"):
            raise ValueError(f"target must be oracle or shortest, got {self.target!r}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {', '.join(TEACHERS)}, got {self.teacher!r}")
        if self.label_where not in ("all", "target-seen"):
            raise ValueError(f"label_where must be all or target-seen, got {self.label_where!r}")
        if not 0.0 < self.oracle_decay <= 1.0:
            raise ValueError(f"oracle_decay must be in (0, 1], got {self.oracle_decay}")

    def oracle_prob_at(self, update):
        """The mixture probability at `update` (0-based; traced or int)."""
        frac = jnp.minimum(update / max(self.oracle_decay * self.num_updates, 1.0), 1.0)
        return self.oracle_prob * (1.0 - frac)


@struct.dataclass
class Labelled:
    """One rollout step of all envs: what the learner saw, what the oracle would do, and the episode bookkeeping."""

    obs: W.StackedObservation
    label: jax.Array  # (N,) int32, the oracle's action
    allowed: jax.Array  # (N, 7) bool, the equally short actions (target "shortest"; else the label one-hot)
    learner_action: jax.Array  # (N,) int32, the learner's own choice (executed or not)
    imitated: jax.Array  # (N,) bool, the policy loss applies (label_where)
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    core_memory: object = ()  # (N, core) the learner's recurrent memory entering the step; () without a core


def teacher_window(cfg: ImitateConfig) -> int:
    """The views an explorer teacher remembers: the frame stack's, or every one (0) for explorer-all."""
    return 0 if cfg.teacher == "explorer-all" else cfg.network.frames


def rollout(s: UpdateSetup, runner: Runner):
    """num_steps of all envs under the oracle/learner mixture -> (runner, steps (T, N), returns (T, N), stats)."""
    cfg, params, n_envs, core = s.cfg, runner.params, s.cfg.num_envs, s.cfg.network.core
    table = s.mission_table(params)
    vstep = jax.vmap(W.train_step, in_axes=(0, 0, 0, None, None))
    beta = cfg.oracle_prob_at(runner.update)

    # the explorer remembers as many views as the stack spans, or every view (explorer-all)
    see_through, window = s.env_params.see_through_walls, teacher_window(cfg)
    fresh = initial_memory(window)

    def teach(env_state, memory):
        """The teacher's (label, allowed, memory); the explorer's memory starts afresh at each episode."""
        if cfg.teacher == "oracle":
            return (*jax.vmap(oracle_decision)(env_state), memory)
        memory = jax.vmap(lambda m, st: remember(m, st, window, see_through))(memory, env_state)
        return (*jax.vmap(explorer_decision)(env_state, memory), memory)

    def act(obs, core_memory):
        """The learner's (policy, value, memory_out); memory_out is () without a core."""
        if core:
            return s.model.apply({"params": params}, obs, core_memory, table, method=ActorCritic.recurrent)
        return (*s.model.apply({"params": params}, obs, table), ())

    def step(carry, _):
        env, ep_return, ep_length, boot, memory, core_memory, key = carry
        key, k_act, k_mix, k_env = jax.random.split(key, 4)
        pi, value, core_out = act(env.obs, core_memory)
        mine = jnp.argmax(pi.logits, axis=-1) if cfg.learner_greedy else pi.sample(seed=k_act)
        label, allowed, memory = teach(env.env, memory)
        if cfg.target == "oracle":
            allowed = jax.nn.one_hot(label, allowed.shape[-1], dtype=bool)
        action = jnp.where(jax.random.uniform(k_mix, (n_envs,)) < beta, label, mine).astype(jnp.int32)
        env_next, _, reward, terminated, truncated, info = vstep(
            jax.random.split(k_env, n_envs), env, action, s.env_params, runner.pool
        )
        boot = keep_final_obs(boot, (info["final_obs"], core_out), terminated, truncated)
        ep_return, ep_length = ep_return + reward, ep_length + 1
        imitated = jnp.ones(n_envs, bool)
        if cfg.label_where == "target-seen":
            imitated = target_in_frames(env.obs.image, env.obs.mission_id).any(-1)
        rec = Labelled(env.obs, label, allowed, mine.astype(jnp.int32), imitated, value, reward, terminated, truncated,
                       ep_return, ep_length, core_memory)  # fmt: skip
        ended = terminated | truncated
        memory = jnp.where(ended[:, None, None, None], fresh, memory)
        core_memory = next_memory(core_out, ended) if core else ()
        ep_return, ep_length = jnp.where(ended, 0.0, ep_return), jnp.where(ended, 0, ep_length)
        return (env_next, ep_return, ep_length, boot, memory, core_memory, key), rec

    key, k_roll = jax.random.split(runner.key)
    boot0 = (runner.env.obs, runner.memory)
    carry0 = (runner.env, runner.ep_return, runner.ep_length, boot0, runner.teacher_memory, runner.memory, k_roll)
    (env, ep_return, ep_length, (boot_obs, boot_memory), memory, core_memory, _), traj = jax.lax.scan(
        step, carry0, None, cfg.num_steps
    )
    if core:
        last_value, boot_value = act(env.obs, core_memory)[1], act(boot_obs, boot_memory)[1]
    else:
        last_value = s.model.apply({"params": params}, env.obs, table, method=ActorCritic.value)
        boot_value = s.model.apply({"params": params}, boot_obs, table, method=ActorCritic.value)
    _, returns = gae(traj.reward, traj.value, traj.terminated, traj.truncated, boot_value, last_value,
                     cfg.gamma, cfg.gae_lambda)  # fmt: skip
    runner = runner.replace(env=env, ep_return=ep_return, ep_length=ep_length, key=key, memory=core_memory,
                            teacher_memory=memory)  # fmt: skip
    runner, stats = _record_episodes(runner, traj)
    agrees = jnp.take_along_axis(traj.allowed, traj.learner_action[..., None], axis=-1)[..., 0]
    stats.update(oracle_prob=beta, learner_agreement=agrees.mean(), imitated=traj.imitated.mean())
    return runner, traj, returns, stats


def imitation_loss(logits: jax.Array, label: jax.Array, allowed: jax.Array, target: str, smoothing: float) -> jax.Array:
    """(B,) the policy loss: cross-entropy to the smoothed one-hot `label` (target "oracle"), or
    -log of the probability the policy gives the `allowed` set (target "shortest": any of the
    equally short actions is right, so the oracle's tie-break is not imitated)."""
    if target == "shortest":
        return jax.nn.logsumexp(logits, axis=-1) - jax.nn.logsumexp(jnp.where(allowed, logits, -jnp.inf), axis=-1)
    return optax.softmax_cross_entropy(logits, optax.smooth_labels(jax.nn.one_hot(label, logits.shape[-1]), smoothing))


def _loss(s: UpdateSetup, params, mb):
    """Imitation and value regression on a minibatch of samples, or with a core of whole rollouts (T, b),
    replayed from their starting memory (as PPO's `_sequence_loss`)."""
    cfg = s.cfg
    if cfg.network.core:
        obs, label, allowed, imitated, returns, core_memory, ended = mb
        pi, value = s.model.apply({"params": params}, obs, core_memory[0], ended, s.mission_table(params),
                                  method=ActorCritic.sequence)  # fmt: skip
        flat = (x.reshape((-1,) + x.shape[2:]) for x in (label, allowed, imitated, returns))
        label, allowed, imitated, returns = flat
    else:
        obs, label, allowed, imitated, returns = mb
        pi, value = s.model.apply({"params": params}, obs, s.mission_table(params))
    weight = imitated.astype(jnp.float32)
    count = jnp.maximum(weight.sum(), 1.0)
    ce = (weight * imitation_loss(pi.logits, label, allowed, cfg.target, cfg.label_smoothing)).sum() / count
    v_loss = jnp.square(returns - value).mean()
    agrees = jnp.take_along_axis(allowed, jnp.argmax(pi.logits, axis=-1)[:, None], axis=-1)[:, 0]
    return ce + cfg.vf_coef * v_loss, dict(ce=ce, v_loss=v_loss, agreement=(weight * agrees).sum() / count)


def learn(s: UpdateSetup, runner: Runner, traj: Labelled, returns):
    """num_epochs x num_minibatches Adam steps of cross-entropy to the oracle's labels -> (runner, metrics)."""
    cfg = s.cfg
    batch = (traj.obs, traj.label, traj.allowed, traj.imitated, returns)
    if cfg.network.core:  # whole rollouts, minibatches of envs (`epoch_minibatches`)
        batch = batch + (traj.core_memory, traj.terminated | traj.truncated)
    else:
        batch = jax.tree.map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), batch)
    batch = jax.tree.map(lambda x: s.constrain(x, P()), batch)  # as PPO's learn: one all-gather per update

    def minibatch_step(carry, mb):
        params, opt_state = carry
        (total, aux), grads = jax.value_and_grad(functools.partial(_loss, s), has_aux=True)(params, mb)
        updates, opt_state = s.tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), dict(aux, total_loss=total,
                                                                        grad_norm=optax.global_norm(grads))

    def epoch(carry, key):
        return jax.lax.scan(minibatch_step, carry, epoch_minibatches(s, key, batch))

    key, k_epochs = jax.random.split(runner.key)
    (params, opt_state), losses = jax.lax.scan(
        epoch, (runner.params, runner.opt_state), jax.random.split(k_epochs, cfg.num_epochs)
    )
    metrics = jax.tree.map(jnp.mean, losses)
    var_ret = returns.var()
    metrics["explained_var"] = jnp.where(var_ret > 0, 1 - (returns - traj.value).var() / var_ret, 0.0)
    metrics["lr"] = learning_rate(cfg, runner.update, cfg.num_updates)
    return runner.replace(params=params, opt_state=opt_state, key=key, update=runner.update + 1), metrics


def update(s: UpdateSetup, runner: Runner, hp=None):
    """One imitation update: a labelled rollout, then the learning epochs (`hp` is unused)."""
    runner, traj, returns, stats = rollout(s, runner)
    runner, metrics = learn(s, runner, traj, returns)
    return runner, dict(metrics, **stats)


class ImitationFunctions(PPOFunctions):
    """PPOFunctions whose update is imitation's (the pool, init, refresh and jitted forms are PPO's)."""

    def __init__(self, setup: UpdateSetup):
        super().__init__(setup)
        self.rollout = functools.partial(rollout, setup)
        self.learn = functools.partial(learn, setup)
        self.update = functools.partial(update, setup)

    def init_runner(self, key, params=None, opt_state=None, update=0) -> Runner:
        """PPO's runner, plus the teacher's memory of every env (nothing seen yet), carried across rollouts."""
        runner = super().init_runner(key, params, opt_state, update)
        fresh = initial_memory(teacher_window(self.cfg))
        return runner.replace(teacher_memory=jnp.broadcast_to(fresh, (self.cfg.num_envs, *fresh.shape)))


@functools.lru_cache(maxsize=8)
def make_imitation(cfg: ImitateConfig, mesh=None) -> ImitationFunctions:
    return ImitationFunctions(UpdateSetup.build(cfg, mesh))


LOSS_KEYS = ("total_loss", "ce", "v_loss", "grad_norm", "explained_var")
CSV_FIELDS = ("lr", "mean_return", "success", "mean_length", "episodes", "oracle_prob", "learner_agreement",
              "agreement", "imitated") + LOSS_KEYS  # fmt: skip


def plot_curve(csv_path: Path, png_path: Path, title: str):
    """Mean reward x 100 and success of the training episodes, the learner's agreement with the oracle, the losses."""
    col = curves.read_columns(csv_path)
    if col is None:
        return
    steps = col["env_steps"]
    fig, (a, b, c) = curves.new_figure(3, (15, 4))
    a.plot(steps, 100 * col["mean_return"], label="mean reward x100")
    a.plot(steps, 100 * col["success"], label="success %", alpha=0.6)
    a.plot(steps, 100 * col["oracle_prob"], label="oracle's share of actions %", ls="--")
    a.set_ylim(0, 100)
    a.set_title(f"{title}: last 100 training episodes")
    b.plot(steps, 100 * col["learner_agreement"], label="on its own states (rollout)")
    b.plot(steps, 100 * col["agreement"], label="on the batch (after training)")
    if "imitated" in col:
        b.plot(steps, 100 * col["imitated"], label="states imitated (--label-where)", ls="--")
    b.set_ylim(0, 100)
    b.set_title("argmax agreement with the oracle (with --target shortest: in its shortest set), %")
    for k in ("ce", "v_loss"):
        c.plot(steps, col[k], label=k)
    c.set_yscale("log")
    c.set_title("losses")
    curves.finish_axes((a, b, c), "env steps")
    curves.save_png(fig, png_path)


def _progress(m: dict, i: int) -> str:
    return (
        f"oracle {m['oracle_prob'][i]:.2f} | agree own {m['learner_agreement'][i]:.3f} batch {m['agreement'][i]:.3f} | "
        f"ce {m['ce'][i]:.4f} vf {m['v_loss'][i]:.4f}"
    )


IMITATE = update_loop.Algorithm(
    name="imitate", script="train/imitate.py", description="Train a jaxgrid executor by imitating the BFS oracle.",
    config_cls=ImitateConfig, make_update=make_imitation, csv_fields=CSV_FIELDS, loss_keys=LOSS_KEYS,
    progress=_progress, plot=plot_curve,
)  # fmt: skip


def train(cfg: ImitateConfig, out, **kwargs) -> dict:
    """Run (or continue) an imitation run writing into `out` (train/update_loop.py's `train`)."""
    return update_loop.train(IMITATE, cfg, out, **kwargs)


def main(argv=None) -> int:
    """Exit codes as train/ppo.py's."""
    return update_loop.main(IMITATE, argv)


if __name__ == "__main__":
    sys.exit(main())
