"""Policy distillation: one executor from the four PPO experts (SPEC A3, Part B 5).

    python train/distill.py                                    # committed teachers, learner from random init
    python train/distill.py --init-from checkpoints/all        # "Distillation from PPO" (Table 9)
    python train/distill.py --init-from checkpoints/all --dagger --rounds 3
    python train/evaluate.py runs/distill-s42 --task all       # evaluates the best checkpoint (held-out loss)

Pipeline. (1) Dataset: `--episodes` fresh episodes per subtask kind, each on one subtask,
with the matching teacher acting greedily (argmax), as the original did; every step stores
the frame-stacked observation and the teacher's full softmax. (2) Learner: the same
network, trained on KL(teacher || learner) over the 7 actions with Adam and the original's
exponential decay (lr 3e-3 x 0.99 per epoch, batch 256, 500 epochs: SPEC Part B 5.3).
(3) `--dagger`: `--rounds` times, the current learner plays fresh episodes, every state it
visits is labelled with the teacher of that episode's subtask, the samples join the
dataset and the learner is trained again (warm start, fresh optimiser and schedule).
Knobs beyond the original, off by default: `--kind-weights goto_goal=2 ...` weights each
sample's KL by its subtask kind; `--kind-episode-factors goto_goal=3 ...` collects that
many times more episodes of a kind (new layouts, where a weight repeats the same samples:
the learner overfits its training episodes, held-out KL ~2x the training KL); and
`--teacher-temperature T` trains on the teachers' distributions at temperature T (< 1
sharpens them towards the greedy action that is evaluated). checkpoints/README.md says
which of them the committed learner used.

How the teachers are run: episodes are laid out as (kind, env) blocks, block k holding
`num_envs` episodes of subtask kind k (`KIND_NAMES` order, the index `MISSION_KIND` gives a
mission). The four teachers share one architecture, so their parameters are stacked on a
leading kind axis and one `vmap` over that axis runs teacher k on block k only: one network
forward per env step, not four. The layouts are drawn in the "all" world and sorted into
the blocks by their mission's kind (see `draw_layouts`), so equal episode counts per kind
are the "all" mix, stratified (with unequal factors, a kind's block drops its episodes past
its count, so every chunk keeps one compiled shape).

Which episodes are kept: all of them by default; `--successful-only` applies the
original's filter (episodes with reward > 0). Why all: the learner is trained on full
distributions, which carry the teacher's preferences in every state it visits, failed
episodes included, and the filter biases the data towards easy layouts and removes exactly
the states near the teachers' mistakes, which the learner will visit too. The price is that
greedy failures that loop until truncation contribute up to 121 steps each; the report
prints the samples per kind so the share is visible, and the filter is one flag away.

Hierarchical mode. The data is collected in training semantics (`hierarchical=False`),
deliberately: there a `done` ends the episode, so every goto_object / toggle / pickup
episode of a teacher ends with the step where the teacher chose `done`, labelled with its
full distribution there: exactly the decision the executor makes in hierarchical execution
when a subtask is finished, and the observation carries no trace of the semantics (image,
direction, mission), so the learner emits `done` there the same way. (goto_goal episodes
end on the goal, without `done`, in both semantics.) Collecting in hierarchical semantics
instead would keep an episode going after its `done`, in post-subtask states that no
teacher was trained for, and fill the data with labels of no use (mostly more `done`).
What hierarchical execution adds is the start of the second and later subtasks of a plan
(a changed world, a frame stack carried over from the previous subtask). Neither teacher
rollouts nor these DAgger rounds (also one subtask per episode; they cover the learner's
own mistakes) reach those states; DAgger over chained subtasks would need the plan loop of
benchmarks/hierarchical.py and is not done here.

The held-out split is by episode (consecutive frames of one episode are near duplicates),
`--heldout` of them; its loss and the argmax agreement with the teacher are printed every
epoch, and the parameters with the lowest held-out loss are checkpointed (the original's
keep-best was broken, SPEC Part B 5.3). One epoch is one jitted call (the minibatch loop
runs inside it, on the dataset held on the device); the minibatches are reshuffled every
epoch (the original shuffled once) and the incomplete last batch is dropped as there. Only
the actor's loss is trained; the critic's head receives no gradient (the original's neither).

Outputs in `--out` (default runs/distill-s<seed>, or runs/distill-ppo-s<seed> with
--init-from): `ckpt/` the best parameters by held-out loss (of the last training phase,
since each DAgger round enlarges the held-out set), `last/` the final parameters and
optimiser state, `curve.csv` and `curve.png`, `summary.json`. The checkpoints carry the
config layout of train/ppo.py (`{"network", "ppo": {"task": "all"}, "distill"}`), so
train/evaluate.py and `ppo.py --init-from` read them.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python train/distill.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train import checkpoint as ckpt
from train import curves
from train import evaluate as ev
from train.network import ActorCritic, NetworkConfig

# The CLI names of the teachers and the committed checkpoints they default to (SPEC Part B
# 5.1: the fine-tuned pickup and toggle experts were the paper's teachers; ours are all four
# fine-tuned from `all`, see checkpoints/README.md).
DEFAULT_TEACHERS = {
    "goto_goal": "checkpoints/goto_goal_ft",
    "goto_object": "checkpoints/goto_object_ft",
    "pickup": "checkpoints/pickup_ft",
    "toggle": "checkpoints/toggle_ft",
}
NUM_KINDS = len(KIND_NAMES)
CSV_FIELDS = (
    "round", "epoch", "samples_seen", "wall_s", "samples_per_s", "lr", "train_loss", "train_agreement",
    "heldout_loss", "heldout_agreement", "best",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    """One distillation run. Learner defaults: SPEC Part B 5.3; the rest are ours."""

    episodes: int = 2000  # teacher episodes per subtask kind
    num_envs: int = 256  # envs per kind run side by side (episodes are collected in chunks of this)
    epochs: int = 500
    batch_size: int = 256
    lr: float = 3e-3
    lr_decay: float = 0.99  # per epoch (PyTorch's ExponentialLR)
    adam_eps: float = 1e-8
    heldout: float = 0.05  # fraction of episodes held out
    successful_only: bool = False
    dagger_rounds: int = 0
    dagger_episodes: int | None = None  # learner episodes per kind and round (default: `episodes`)
    dagger_epochs: int | None = None  # epochs per round (default: `epochs`)
    eval_batch: int = 4096
    room_counts: tuple[int, ...] | None = None  # None = the subtask worlds' default (2, 3, 4)
    kind_weights: tuple[float, ...] = (1.0,) * NUM_KINDS  # KL weight per subtask kind (`KIND_NAMES` order)
    # episodes of each kind = factor x `episodes` (teacher data) or x `dagger_episodes` (rounds): more
    # distinct episodes of a kind, where a KL weight only repeats the same ones (`KIND_NAMES` order)
    kind_episode_factors: tuple[float, ...] = (1.0,) * NUM_KINDS
    teacher_temperature: float = 1.0  # < 1 sharpens the teachers' distributions towards their argmax
    seed: int = 42

    def __post_init__(self):
        for name in ("episodes", "num_envs", "epochs", "batch_size", "eval_batch"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("dagger_episodes", "dagger_epochs"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.dagger_rounds < 0:
            raise ValueError(f"dagger_rounds must be >= 0, got {self.dagger_rounds}")
        if not 0.0 <= self.heldout < 1.0:
            raise ValueError(f"heldout must be in [0, 1), got {self.heldout}")
        if not 0.0 < self.lr_decay <= 1.0:
            raise ValueError(f"lr_decay must be in (0, 1], got {self.lr_decay}")
        if not self.teacher_temperature > 0:
            raise ValueError(f"teacher_temperature must be positive, got {self.teacher_temperature}")
        for name in ("kind_weights", "kind_episode_factors"):
            values = getattr(self, name)
            if len(values) != NUM_KINDS or not all(v > 0 for v in values):
                raise ValueError(f"{name} must be {NUM_KINDS} positive numbers ({', '.join(KIND_NAMES)}), got {values}")
        self.world()  # validates room_counts

    def world(self) -> jaxgrid.EnvParams:
        """The "all" world (a uniform subtask kind per episode, training semantics: `done`
        ends the episode), in which every episode is drawn and stepped."""
        overrides = {} if self.room_counts is None else {"room_counts": tuple(self.room_counts)}
        return jaxgrid.params_for_task("all", **overrides)

    def kind_episodes(self, episodes: int) -> tuple[int, ...]:
        """Episodes per kind (`KIND_NAMES` order) for a base count of `episodes` per kind."""
        return tuple(max(1, round(episodes * f)) for f in self.kind_episode_factors)

    def replace(self, **changes) -> DistillConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- teachers ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Teachers:
    """The four experts. `params` is their parameter trees stacked on a leading axis of
    length 4, row k = the teacher of `KIND_NAMES[k]`; `paths` in the same order."""

    network: NetworkConfig
    params: dict
    paths: tuple[str, ...]


def stack_trees(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def load_teachers(paths: dict[str, str]) -> Teachers:
    """Read the teacher checkpoints named by CLI name (`DEFAULT_TEACHERS` keys).

    Every path is resolved before anything is loaded or compiled, so a missing teacher
    fails at once with a `CheckpointError` naming it and its path."""
    unknown = sorted(set(paths) - set(DEFAULT_TEACHERS))
    if unknown:
        raise ValueError(f"unknown teacher {', '.join(unknown)}; expected names from {', '.join(DEFAULT_TEACHERS)}")
    missing = sorted(set(DEFAULT_TEACHERS) - set(paths))
    if missing:
        raise ValueError(f"no checkpoint given for teacher {', '.join(missing)}")
    for name in KIND_NAMES:
        try:
            ckpt.resolve(paths[name])
        except ckpt.CheckpointError as e:
            raise ckpt.CheckpointError(f"teacher {name}: {e}") from None
    models, params, resolved = [], [], []
    for name in KIND_NAMES:
        try:
            model, p, restored = ev.load_model(paths[name])
        except ckpt.CheckpointError as e:
            raise ckpt.CheckpointError(f"teacher {name}: {e}") from None
        models.append(model)
        params.append(p)
        resolved.append(str(restored.path))
    networks = {m.config for m in models}
    if len(networks) > 1:
        raise ckpt.CheckpointError(f"the teachers' network configs differ ({', '.join(resolved)}); they must share one")
    return Teachers(network=models[0].config, params=stack_trees(params), paths=tuple(resolved))


def actor_logits(model: ActorCritic, params, obs: W.StackedObservation, table) -> jax.Array:
    """(B, 7) policy logits; the critic is not computed."""
    return model.apply({"params": params}, obs, table, method=ActorCritic.logits)


def mission_table(model: ActorCritic, params) -> jax.Array:
    return model.apply({"params": params}, method=ActorCritic.mission_table)


# --- dataset -------------------------------------------------------------------------


@struct.dataclass
class Dataset:
    """Samples (S,), host NumPy or device arrays.

    obs: StackedObservation with image (S, 4, 7, 7, 3) uint8, direction (S, 4, 4) uint8,
        mission (S, 32) uint8 (tokens < 32, stored narrow), mission_id (S,) int32.
    probs: (S, 7) float32, the labelling teacher's softmax at that observation.
    episode: (S,) int32, the episode a sample belongs to (unique within a dataset).
    """

    obs: W.StackedObservation
    probs: jax.Array
    episode: jax.Array

    def __len__(self) -> int:
        return int(self.probs.shape[0])

    @property
    def kind(self) -> np.ndarray:
        """(S,) the subtask kind of each sample (`KIND_NAMES` index)."""
        return MISSION_KIND[np.asarray(self.obs.mission_id)]


def concat_datasets(parts: list[Dataset]) -> Dataset:
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def take(data: Dataset, rows) -> Dataset:
    return jax.tree.map(lambda x: x[rows], data)


@functools.lru_cache(maxsize=None)
def _rollout_fn(network: NetworkConfig, step_params: jaxgrid.EnvParams, learner_acts: bool):
    """Jitted (teacher_params (4, ...), learner_params | None, states (4, B), first obs (4, B))
    -> per step (T = max_steps, 4, B): obs, teacher probs, active; and reward (4, B).

    The acting policy is the teacher of each block (`learner_acts=False`) or the learner;
    the labels are always the block's teacher. `active` marks the steps before an episode's
    end; later steps are computed (fixed-length scan) and discarded."""
    model = ActorCritic(network)
    step = jax.vmap(jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None)), in_axes=(None, 0, 0, None))
    push = jax.vmap(jax.vmap(W.stack_push))
    teachers_logits = jax.vmap(functools.partial(actor_logits, model))  # over the kind axis

    @jax.jit
    def run(teacher_params, learner_params, states, obs):
        k, b = states.step_count.shape
        stacked = jax.vmap(jax.vmap(W.stack_first))(obs)
        t_tables = jax.vmap(functools.partial(mission_table, model))(teacher_params)
        l_table = mission_table(model, learner_params) if learner_acts else None

        def body(carry, _):
            state, stacked, active, reward = carry
            t_logits = teachers_logits(teacher_params, stacked, t_tables)  # (4, B, 7)
            if learner_acts:
                flat = jax.tree.map(lambda x: x.reshape((k * b,) + x.shape[2:]), stacked)
                action = jnp.argmax(actor_logits(model, learner_params, flat, l_table), axis=-1).reshape(k, b)
            else:
                action = jnp.argmax(t_logits, axis=-1)
            state, obs, r, terminated, truncated, _ = step(None, state, action.astype(jnp.int32), step_params)
            record = (stacked.replace(mission=stacked.mission.astype(jnp.uint8)), jax.nn.softmax(t_logits), active)
            reward = reward + jnp.where(active, r, 0.0)
            active = active & ~(terminated | truncated)
            return (state, push(stacked, obs), active, reward), record

        init = (states, stacked, jnp.ones((k, b), bool), jnp.zeros((k, b), jnp.float32))
        (_, _, _, reward), (obs_t, probs_t, active_t) = jax.lax.scan(body, init, None, step_params.max_steps)
        return dict(obs=obs_t, probs=probs_t, active=active_t, reward=reward)

    return run


def draw_layouts(cfg: DistillConfig, key: jax.Array, per_kind: int):
    """(states, first obs), each leaf (4, per_kind, ...): fresh layouts, block k of subtask kind k.

    Drawn from the "all" world and sorted by the kind of their mission: conditioned on its
    kind, an "all" layout has the distribution of that kind's own world (the generator picks
    the kind first and rejects on that kind's targets), and one world means one compiled
    generator (a compile costs 10-30 s here) instead of four. Draws 2 x 4 x per_kind layouts
    per call (always the same shape, so compiled once) until every kind has per_kind."""
    n_draw = 2 * NUM_KINDS * per_kind
    picked: list[list] = [[] for _ in KIND_NAMES]
    for i in range(1000):
        states, obs = ev.eval_layouts(cfg.world(), jax.random.split(jax.random.fold_in(key, i), n_draw))
        kinds = MISSION_KIND[np.asarray(states.mission_id)]
        for k in range(NUM_KINDS):
            need = per_kind - sum(len(rows) for rows, _ in picked[k])
            rows = np.flatnonzero(kinds == k)[:need]
            if rows.size:
                picked[k].append((rows, (states, obs)))
        if all(sum(len(rows) for rows, _ in picked[k]) == per_kind for k in range(NUM_KINDS)):
            break
    else:  # pragma: no cover (a kind is drawn with probability 1/4 per layout)
        raise RuntimeError("could not draw layouts of every subtask kind")
    blocks = [
        jax.tree.map(lambda *xs: jnp.concatenate(xs), *[take(layout, rows) for rows, layout in picked[k]])
        for k in range(NUM_KINDS)
    ]
    return stack_trees([b[0] for b in blocks]), stack_trees([b[1] for b in blocks])


def collect(
    cfg: DistillConfig, teachers: Teachers, key: jax.Array, episodes: int, learner_params=None,
    successful_only: bool | None = None, first_episode: int = 0,
) -> tuple[Dataset, dict]:  # fmt: skip
    """Fresh episodes, `cfg.kind_episodes(episodes)` of each subtask kind, labelled by their kind's teacher.

    With `learner_params` the learner acts (greedily) instead of the teacher: DAgger. Returns
    the samples (host NumPy, grouped by episode in time order, episodes numbered from
    `first_episode`) and per-kind stats {kind: {episodes, success, reward_x100, samples}} of
    the acting policy, plus "env_steps" and "wall_s"."""
    successful_only = cfg.successful_only if successful_only is None else successful_only
    run = _rollout_fn(teachers.network, cfg.world(), learner_params is not None)
    per_kind = np.asarray(cfg.kind_episodes(episodes))
    b = min(cfg.num_envs, int(per_kind.max()))
    parts, rewards, env_steps = [], [[] for _ in KIND_NAMES], 0
    t0 = time.perf_counter()
    next_episode = first_episode
    for c in range(math.ceil(per_kind.max() / b)):
        states, obs = draw_layouts(cfg, jax.random.fold_in(key, c), b)
        out = jax.device_get(run(teachers.params, learner_params, states, obs))
        # every block runs b envs (one compiled shape); a kind that already has its count drops the rest
        n_valid = np.clip(per_kind - c * b, 0, b)
        keep = np.arange(b)[None, :] < n_valid[:, None]
        for k in range(NUM_KINDS):
            rewards[k].append(out["reward"][k, : n_valid[k]])
        env_steps += int((out["active"] & keep[None]).sum())
        if successful_only:
            keep &= out["reward"] > 0
        # (T, K, B, ...) -> (K, B, T, ...): samples grouped by episode, in time order
        mask = np.moveaxis(out["active"], 0, -1) & keep[:, :, None]
        rows = lambda x: np.moveaxis(x, 0, 2)[mask]  # noqa: E731
        ep_ids = next_episode + np.arange(NUM_KINDS * b, dtype=np.int32).reshape(NUM_KINDS, b)
        next_episode += NUM_KINDS * b
        parts.append(
            Dataset(
                obs=jax.tree.map(rows, out["obs"]),
                probs=rows(out["probs"]),
                episode=np.broadcast_to(ep_ids[:, :, None], mask.shape)[mask],
            )
        )
    data = concat_datasets(parts)
    data = data.replace(episode=np.unique(data.episode, return_inverse=True)[1].astype(np.int32) + first_episode)
    per_kind_samples = np.bincount(data.kind, minlength=NUM_KINDS)
    stats = {}
    for k, kind in enumerate(KIND_NAMES):
        r = np.concatenate(rewards[k])
        stats[kind] = dict(
            episodes=int(r.size), success=float((r > 0).mean()), reward_x100=float(100 * r.mean()),
            samples=int(per_kind_samples[k]),
        )  # fmt: skip
    stats["env_steps"] = env_steps
    stats["wall_s"] = time.perf_counter() - t0
    return data, stats


def split_heldout(data: Dataset, fraction: float, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """(train rows, held-out rows): whole episodes are held out, `fraction` of them (at least
    one when fraction > 0 and there are two or more episodes)."""
    episodes = np.unique(data.episode)
    n_held = 0 if fraction == 0 or episodes.size < 2 else max(1, int(round(fraction * episodes.size)))
    held = np.asarray(jax.random.permutation(key, episodes.size))[:n_held]
    is_held = np.isin(data.episode, episodes[held])
    return np.flatnonzero(~is_held).astype(np.int32), np.flatnonzero(is_held).astype(np.int32)


# --- the learner ---------------------------------------------------------------------


def kl_divergence(teacher_probs: jax.Array, learner_logits: jax.Array) -> jax.Array:
    """KL(teacher || learner) per sample, (..., 7) -> (...); 0 log 0 = 0."""
    log_q = jax.nn.log_softmax(learner_logits, axis=-1)
    return jnp.sum(jax.scipy.special.xlogy(teacher_probs, teacher_probs) - teacher_probs * log_q, axis=-1)


def sharpen(probs: jax.Array, temperature: float) -> jax.Array:
    """softmax(log p / T): the teacher's distribution at temperature T, same argmax (T = 1: p itself)."""
    if temperature == 1.0:
        return probs
    return jax.nn.softmax(jnp.log(jnp.maximum(probs, 1e-30)) / temperature, axis=-1)


def epoch_lr(cfg: DistillConfig, epoch: int) -> float:
    """The learning rate of epoch 1, 2, ...: lr x lr_decay per finished epoch (PyTorch's ExponentialLR)."""
    return cfg.lr * cfg.lr_decay ** (epoch - 1)


def capacity(n: int) -> int:
    """n rounded up to 2^k or 1.5 x 2^k (at least 256): padding costs at most a third of the memory.

    The device dataset and its row lists are padded to this size, so the jitted learner
    compiles once per size class instead of once per dataset size (DAgger rounds, tests)."""
    n = max(int(n), 256)
    shift = max(n.bit_length() - 2, 0)
    return ((n + (1 << shift) - 1) >> shift) << shift


def pad_rows(x: np.ndarray, size: int) -> np.ndarray:
    return np.concatenate([x, np.zeros((size - x.shape[0],) + x.shape[1:], x.dtype)])


@dataclasses.dataclass(frozen=True)
class Learner:
    """The learner's jitted functions for one (network, batch size, Adam eps); `make_learner`.

    train_epoch(params, opt_state, data, train_rows, n_train, lr, key) -> (params, opt_state,
        {"loss", "agreement"}: means over the epoch's minibatches). One epoch in one call: the
        first n_train entries of train_rows (C,) int32 are the training split, shuffled afresh;
        n_train // batch_size minibatches (the incomplete last one dropped) are gathered from
        the device dataset inside a `fori_loop`, each one Adam step at learning rate `lr`.
    evaluate(params, data, rows (n_b, b), weight (n_b, b)) -> (mean KL, mean agreement) over
        the weighted rows (weight 0 = padding); the KL also weighted by kind as in training.
    """

    tx: optax.GradientTransformation
    train_epoch: callable
    evaluate: callable


@functools.lru_cache(maxsize=None)
def make_learner(
    network: NetworkConfig, batch_size: int, adam_eps: float = 1e-8, kind_weights: tuple[float, ...] = (1.0,) * NUM_KINDS,
    teacher_temperature: float = 1.0,
) -> Learner:
    model = ActorCritic(network)
    # the KL of a sample is weighted by its subtask kind (via its mission); each mean is
    # normalised by its weights, so uniform weights give the plain mean
    mission_weight = jnp.asarray(np.asarray(kind_weights, np.float32)[MISSION_KIND])
    # the learning rate is a state entry set on every call: the schedule lives on the host and
    # one compilation serves every dataset size class and epoch
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=0.0, eps=adam_eps)

    def loss_fn(params, batch: Dataset):
        logits = actor_logits(model, params, batch.obs, mission_table(model, params))
        agree = jnp.argmax(logits, axis=-1) == jnp.argmax(batch.probs, axis=-1)
        w = mission_weight[batch.obs.mission_id]
        target = sharpen(batch.probs, teacher_temperature)
        return (w * kl_divergence(target, logits)).sum() / w.sum(), agree.mean()

    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def train_epoch(params, opt_state, data: Dataset, train_rows, n_train, lr, key):
        c = train_rows.shape[0]
        order = train_rows[jnp.argsort(jnp.where(jnp.arange(c) < n_train, jax.random.uniform(key, (c,)), 2.0))]
        steps = n_train // batch_size
        opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)

        def minibatch(i, carry):
            params, opt_state, loss_sum, agree_sum = carry
            rows = jax.lax.dynamic_slice(order, (i * batch_size,), (batch_size,))
            (loss, agree), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, take(data, rows))
            updates, opt_state = tx.update(grads, opt_state, params)
            return optax.apply_updates(params, updates), opt_state, loss_sum + loss, agree_sum + agree

        params, opt_state, loss, agree = jax.lax.fori_loop(0, steps, minibatch, (params, opt_state, 0.0, 0.0))
        n = jnp.maximum(steps, 1)
        return params, opt_state, dict(loss=loss / n, agreement=agree / n)

    @jax.jit
    def evaluate(params, data: Dataset, rows, weight):
        table = mission_table(model, params)

        def batch(totals, x):
            r, w = x
            b = take(data, r)
            logits = actor_logits(model, params, b.obs, table)
            agree = jnp.argmax(logits, axis=-1) == jnp.argmax(b.probs, axis=-1)
            kw = w * mission_weight[b.obs.mission_id]
            kl = (kw * kl_divergence(sharpen(b.probs, teacher_temperature), logits)).sum()
            return (totals[0] + kl, totals[1] + (w * agree).sum(), totals[2] + kw.sum()), None

        (loss, agree, kl_weight), _ = jax.lax.scan(batch, (0.0, 0.0, 0.0), (rows, weight))
        return loss / jnp.maximum(kl_weight, 1e-12), agree / jnp.maximum(weight.sum(), 1.0)

    return Learner(tx, train_epoch, evaluate)


def eval_batches(rows: np.ndarray, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows padded to `capacity(len(rows))` in whole batches: (n_b, b) rows and 0/1 weights."""
    size = capacity(rows.size)
    batch = min(batch, size)
    size = -(-size // batch) * batch
    weight = np.zeros(size, np.float32)
    weight[: rows.size] = 1.0
    return pad_rows(rows.astype(np.int32), size).reshape(-1, batch), weight.reshape(-1, batch)


# --- the host loop -------------------------------------------------------------------


class Run:
    """The output folder of one distillation run: CSV, plot and checkpoints."""

    def __init__(self, out: Path, cfg: DistillConfig, network: NetworkConfig, extra: dict, log):
        self.out, self.cfg, self.network, self.extra, self.log = out, cfg, network, extra, log
        if ckpt.latest_step_dir(out) is not None or (out / "last").exists():
            raise ckpt.CheckpointError(f"{out} already holds checkpoints; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        self.csv_path = out / "curve.csv"
        with open(self.csv_path, "w", newline="") as f:
            csv.DictWriter(f, CSV_FIELDS).writeheader()
        self.samples_seen = 0
        self.t_start = time.perf_counter()

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.t_start

    def config(self) -> dict:
        distill = dict(self.cfg.to_dict(), **self.extra)
        return dict(network=self.network.to_dict(), ppo=dict(task="all"), distill=distill)

    def save(self, folder: str, params, meta: dict, opt_state=None, max_to_keep: int = 1) -> Path:
        meta = dict(meta, samples_seen=self.samples_seen, wall_s=round(self.wall_s, 2), jax_version=jax.__version__)
        return ckpt.save(self.out / folder, self.samples_seen, params, self.config(), meta, opt_state, max_to_keep)

    def write_row(self, row: dict):
        with open(self.csv_path, "a", newline="") as f:
            csv.DictWriter(f, CSV_FIELDS).writerow(row)


def fit(run: Run, params, data: Dataset, train_rows, held_rows, epochs: int, round_: int, key) -> dict:
    """Train the learner for `epochs` on the device dataset; checkpoint the best by held-out loss.

    Returns {"params" (best), "last_params", "best_loss", "best_agreement", "best_epoch", "wall_s"}.
    Without a held-out split the training loss picks the best."""
    cfg = run.cfg
    steps = train_rows.size // cfg.batch_size
    if steps == 0:
        raise ValueError(f"the training split has {train_rows.size} samples, fewer than one batch of {cfg.batch_size}")
    learner = make_learner(run.network, cfg.batch_size, cfg.adam_eps, tuple(cfg.kind_weights), cfg.teacher_temperature)
    size = capacity(len(data))  # the data and the row list share one padded size: one compile per size class
    device_data = jax.device_put(jax.tree.map(lambda x: pad_rows(x, size), data))
    train_dev = jnp.asarray(pad_rows(train_rows.astype(np.int32), size))
    held = eval_batches(held_rows, cfg.eval_batch) if held_rows.size else None
    params = jax.tree.map(jnp.array, params)  # a copy: train_epoch donates its inputs
    opt_state = learner.tx.init(params)
    best = dict(best_loss=math.inf, best_agreement=float("nan"), best_epoch=0, params=None)
    t0 = time.perf_counter()
    for epoch in range(1, epochs + 1):
        t = time.perf_counter()
        key, k_epoch = jax.random.split(key)
        lr = epoch_lr(cfg, epoch)
        params, opt_state, m = learner.train_epoch(
            params, opt_state, device_data, train_dev, train_rows.size, lr, k_epoch
        )
        m = jax.device_get(m)
        dt = time.perf_counter() - t
        if held is not None:
            h_loss, h_agree = map(float, jax.device_get(learner.evaluate(params, device_data, *held)))
        else:
            h_loss, h_agree = float("nan"), float("nan")
        if not np.isfinite(m["loss"]) or (held is not None and not np.isfinite(h_loss)):
            raise FloatingPointError(
                f"non-finite loss in round {round_} epoch {epoch} (train {m['loss']}, held-out {h_loss}); "
                "the best checkpoint so far is kept"
            )
        run.samples_seen += steps * cfg.batch_size
        score = h_loss if held is not None else float(m["loss"])
        improved = score < best["best_loss"]
        if improved:
            # a copy: `params` is donated to the next epoch
            params_copy = jax.tree.map(jnp.array, params)
            best = dict(best_loss=score, best_agreement=h_agree, best_epoch=epoch, params=params_copy)
            run.save(
                ckpt.CKPT_DIR, best["params"],
                dict(round=round_, epoch=epoch, heldout_loss=h_loss, heldout_agreement=h_agree,
                     train_loss=float(m["loss"])),
            )  # fmt: skip
        sps = steps * cfg.batch_size / dt
        run.write_row(
            dict(
                round=round_, epoch=epoch, samples_seen=run.samples_seen, wall_s=round(run.wall_s, 2),
                samples_per_s=round(sps), lr=lr, train_loss=float(m["loss"]), train_agreement=float(m["agreement"]),
                heldout_loss=h_loss, heldout_agreement=h_agree, best=int(improved),
            )  # fmt: skip
        )
        run.log(
            f"[distill] round {round_} epoch {epoch}/{epochs} "
            f"{'compiling' if epoch == 1 else f'{sps:,.0f} samples/s'} | train KL {m['loss']:.4f} "
            f"agree {m['agreement']:.3f} | held-out KL {h_loss:.4f} agree {h_agree:.3f} | lr {lr:.2e}"
            f"{' | best' if improved else ''}"
        )
        if epoch % 25 == 0 or epoch == epochs:
            plot_curve(run.csv_path, run.out / "curve.png")
    last = run.save(
        "last", params, dict(round=round_, epoch=epochs, heldout_loss=h_loss, heldout_agreement=h_agree),
        opt_state=opt_state,
    )  # fmt: skip
    best.update(last_params=params, last_path=str(last), wall_s=time.perf_counter() - t0)
    return best


def plot_curve(csv_path: Path, png_path: Path):
    """Train and held-out KL (log scale) and argmax agreement against epochs (all rounds in sequence)."""
    col = curves.read_columns(csv_path)
    if col is None:
        return
    x = np.arange(1, len(col["round"]) + 1)
    fig, (a, b) = curves.new_figure(2, (11, 4))
    a.plot(x, col["train_loss"], label="train KL")
    a.plot(x, col["heldout_loss"], label="held-out KL")
    a.set_yscale("log")
    a.set_title("KL(teacher || learner)")
    b.plot(x, 100 * col["train_agreement"], label="train")
    b.plot(x, 100 * col["heldout_agreement"], label="held-out")
    b.set_ylim(0, 100)
    b.set_title("argmax agreement with the teacher, %")
    rounds = col["round"]
    for ax in (a, b):
        for i in np.flatnonzero(np.diff(rounds)):
            ax.axvline(i + 1.5, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("epoch (DAgger rounds in sequence)")
        ax.legend()
        ax.grid(alpha=0.3)
    curves.save_png(fig, png_path)


def _stats_lines(stats: dict, who: str) -> list[str]:
    lines = [f"{'subtask':<12} {'episodes':>8} {'success %':>9} {'reward x100':>11} {'samples':>9}"]
    for kind in KIND_NAMES:
        s = stats[kind]
        lines.append(
            f"{kind:<12} {s['episodes']:>8} {100 * s['success']:>9.1f} {s['reward_x100']:>11.1f} {s['samples']:>9,}"
        )
    lines.append(f"{who}: {stats['env_steps']:,} env steps in {stats['wall_s']:.1f} s")
    return lines


def distill(
    cfg: DistillConfig, teacher_paths: dict[str, str], out: str | os.PathLike, init_from: str | None = None,
    log=print,
) -> dict:  # fmt: skip
    """The whole run: collect, train, and the DAgger rounds. Returns the summary (also written to out/summary.json)."""
    out = Path(out)
    if init_from is not None:
        ckpt.resolve(init_from)  # fail before any work
    teachers = load_teachers(teacher_paths)
    if init_from is not None:
        model, params, source = ev.load_model(init_from)
        if model.config != teachers.network:
            raise ckpt.CheckpointError(f"--init-from {source.path}: its network config differs from the teachers'")
        log(f"[distill] learner initialised from {source.path} ({source.config.get('ppo', {}).get('task')})")
    else:
        from train.network import init_params

        params = init_params(jax.random.fold_in(jax.random.key(cfg.seed), 1), teachers.network)[1]
    run = Run(out, cfg, teachers.network, dict(teachers=list(teachers.paths), init_from=init_from), log)
    for kind, path, w in zip(KIND_NAMES, teachers.paths, cfg.kind_weights):
        log(f"[distill] teacher {kind}: {path}" + (f" (KL weight {w:g})" if w != 1.0 else ""))
    key = jax.random.key(cfg.seed)
    k_collect, k_split, k_fit, k_dagger = jax.random.split(key, 4)

    data, stats = collect(cfg, teachers, k_collect, cfg.episodes)
    log(f"[distill] teacher dataset ({'successful episodes only' if cfg.successful_only else 'all episodes'}):")
    for line in _stats_lines(stats, "teachers"):
        log("  " + line)
    train_rows, held_rows = split_heldout(data, cfg.heldout, k_split)
    log(f"[distill] {len(data):,} samples: {train_rows.size:,} train, {held_rows.size:,} held-out "
        f"({np.unique(data.episode[held_rows]).size} episodes)")  # fmt: skip
    summary = dict(
        config=cfg.to_dict(), teachers=dict(zip(KIND_NAMES, teachers.paths)), init_from=init_from,
        teacher_dataset=dict(
            stats, samples=len(data), train_samples=int(train_rows.size), heldout_samples=int(held_rows.size)
        ),
        rounds=[],
    )  # fmt: skip
    result = fit(run, params, data, train_rows, held_rows, cfg.epochs, 0, k_fit)
    summary["rounds"].append(_round_summary(0, result, len(data), None))

    for r in range(1, cfg.dagger_rounds + 1):
        k_round = jax.random.fold_in(k_dagger, r)
        k_c, k_s, k_f = jax.random.split(k_round, 3)
        new, stats = collect(
            cfg, teachers, k_c, cfg.dagger_episodes or cfg.episodes, learner_params=result["params"],
            successful_only=False, first_episode=int(data.episode.max()) + 1,
        )  # fmt: skip
        log(f"[distill] DAgger round {r}: the learner's own episodes, labelled by the teachers:")
        for line in _stats_lines(stats, "learner"):
            log("  " + line)
        new_train, new_held = split_heldout(new, cfg.heldout, k_s)
        train_rows = np.concatenate([train_rows, new_train + len(data)])
        held_rows = np.concatenate([held_rows, new_held + len(data)])
        data = concat_datasets([data, new])
        log(f"[distill] aggregated: {len(data):,} samples ({train_rows.size:,} train, {held_rows.size:,} held-out)")
        result = fit(run, result["params"], data, train_rows, held_rows, cfg.dagger_epochs or cfg.epochs, r, k_f)
        summary["rounds"].append(_round_summary(r, result, len(data), stats))

    plot_curve(run.csv_path, out / "curve.png")
    summary.update(best_checkpoint=str(ckpt.latest_step_dir(out)), wall_s=run.wall_s)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    last = summary["rounds"][-1]
    log(
        f"[distill] done in {run.wall_s:.0f} s: best held-out KL {last['best_loss']:.4f} "
        f"agreement {last['best_agreement']:.3f} (round {last['round']} epoch {last['best_epoch']}); "
        f"checkpoint {summary['best_checkpoint']}"
    )
    return summary


def _round_summary(r: int, result: dict, samples: int, learner_stats: dict | None) -> dict:
    d = dict(
        round=r, samples=samples, best_loss=result["best_loss"], best_agreement=result["best_agreement"],
        best_epoch=result["best_epoch"], wall_s=result["wall_s"],
    )  # fmt: skip
    if learner_stats is not None:
        d["learner_rollouts"] = learner_stats
    return d


# --- CLI -----------------------------------------------------------------------------


def parse_teachers(items: list[str] | None) -> dict[str, str]:
    """["pickup=PATH", ...] over the defaults; raises ValueError on a malformed or unknown item."""
    paths = dict(DEFAULT_TEACHERS)
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not path:
            raise ValueError(f"--teachers expects NAME=CKPT items, got {item!r}")
        if name not in DEFAULT_TEACHERS:
            raise ValueError(f"unknown teacher {name!r}; expected one of {', '.join(DEFAULT_TEACHERS)}")
        paths[name] = path
    return paths


def parse_args(argv=None) -> argparse.Namespace:
    d = DistillConfig()
    p = argparse.ArgumentParser(prog="train/distill.py", description="Distil the four PPO experts into one executor.")
    p.add_argument("--teachers", nargs="+", metavar="NAME=CKPT",
                   help="teacher checkpoints by subtask (default: " + ", ".join(f"{k}={v}" for k, v in DEFAULT_TEACHERS.items()) + ")")
    p.add_argument("--init-from", default=None, metavar="CKPT", help="learner starts from these parameters (e.g. checkpoints/all); default random init")
    p.add_argument("--dagger", action="store_true", help="after the teacher-data training, run --rounds DAgger rounds")
    p.add_argument("--rounds", type=int, default=3, help="DAgger rounds (with --dagger; default 3)")
    p.add_argument("--episodes", type=int, default=d.episodes, help=f"teacher episodes per subtask kind (default {d.episodes})")
    p.add_argument("--dagger-episodes", type=int, default=None, help="learner episodes per kind per round (default --episodes)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"learner epochs on the teacher data (default {d.epochs})")
    p.add_argument("--dagger-epochs", type=int, default=None, help="epochs per DAgger round (default --epochs)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"minibatch size (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate of the first epoch (default {d.lr})")
    p.add_argument("--lr-decay", type=float, default=d.lr_decay, help=f"learning-rate factor per epoch (default {d.lr_decay})")
    p.add_argument("--heldout", type=float, default=d.heldout, help=f"fraction of episodes held out (default {d.heldout})")
    p.add_argument("--successful-only", action="store_true", help="keep only the teachers' successful episodes (the original's filter)")
    p.add_argument("--num-envs", type=int, default=d.num_envs, help=f"envs per subtask kind run side by side (default {d.num_envs})")
    p.add_argument("--kind-weights", nargs="+", default=None, metavar="KIND=W",
                   help="weight of each subtask kind's KL, e.g. goto_goal=2 (default 1 for every kind)")
    p.add_argument("--kind-episode-factors", nargs="+", default=None, metavar="KIND=F",
                   help="collect F times --episodes (and --dagger-episodes) episodes of KIND, e.g. goto_goal=3 "
                        "(default 1 for every kind)")
    p.add_argument("--teacher-temperature", type=float, default=d.teacher_temperature,
                   help="train on the teachers' distributions at this temperature (< 1 sharpens towards their greedy "
                        "action, which is what the greedy evaluation runs; default 1, the plain KL)")
    p.add_argument("--rooms", default=None, help="room counts, e.g. 1 or 2,3,4 (default: the subtask worlds')")
    p.add_argument("--seed", type=int, default=d.seed, help=f"data, split and init seed (default {d.seed})")
    p.add_argument("--out", default=None, help="run directory (default runs/distill[-ppo]-s<seed>)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the summary here")
    return p.parse_args(argv)


def parse_kind_weights(items: list[str] | None, option: str = "--kind-weights") -> tuple[float, ...]:
    """["goto_goal=2", ...] -> one number per kind in `KIND_NAMES` order (1 where not given);
    `option` names the flag in errors."""
    weights = dict.fromkeys(KIND_NAMES, 1.0)
    for item in items or []:
        name, sep, value = item.partition("=")
        if name not in weights or not sep:
            raise ValueError(f"{option} expects KIND=X with KIND one of {', '.join(KIND_NAMES)}, got {item!r}")
        try:
            weights[name] = float(value)
        except ValueError:
            raise ValueError(f"{option} {item!r}: {value!r} is not a number") from None
    return tuple(weights.values())


def config_from_args(args) -> DistillConfig:
    rooms = None if args.rooms is None else tuple(int(r) for r in args.rooms.split(","))
    return DistillConfig(
        episodes=args.episodes, num_envs=args.num_envs, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        lr_decay=args.lr_decay, heldout=args.heldout, successful_only=args.successful_only,
        dagger_rounds=args.rounds if args.dagger else 0, dagger_episodes=args.dagger_episodes,
        dagger_epochs=args.dagger_epochs, room_counts=rooms, kind_weights=parse_kind_weights(args.kind_weights),
        kind_episode_factors=parse_kind_weights(args.kind_episode_factors, "--kind-episode-factors"),
        teacher_temperature=args.teacher_temperature, seed=args.seed,
    )  # fmt: skip


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        cfg = config_from_args(args)
        teachers = parse_teachers(args.teachers)
        out = args.out or f"runs/distill{'-ppo' if args.init_from else ''}-s{args.seed}"
        summary = distill(cfg, teachers, out, init_from=args.init_from)
    except (ckpt.CheckpointError, ValueError, FloatingPointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1 if isinstance(e, FloatingPointError) else 2
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
