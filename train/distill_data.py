"""Distillation's data: the four teachers stacked on a kind axis, and the episodes they (or,
in DAgger, the learner) play, every step labelled with the teacher's full softmax.

Episodes are laid out as (kind, env) blocks, block k holding `num_envs` episodes of subtask
kind k (`KIND_NAMES` order); one `vmap` over the kind axis runs teacher k on block k only:
one network forward per env step, not four (docs/DESIGN.md, "Distillation").
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train import checkpoint as ckpt
from train.distill_config import DEFAULT_TEACHERS, NUM_KINDS, DistillConfig
from train.evaluate import eval_layouts
from train.executors import load_model
from train.network import ActorCritic, NetworkConfig


@dataclasses.dataclass(frozen=True)
class Teachers:
    """The four experts. `params` is their parameter trees stacked on a leading axis of
    length 4, row k = the teacher of `KIND_NAMES[k]`; `paths` in the same order."""

    network: NetworkConfig
    params: dict
    paths: tuple[str, ...]


def stack_trees(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def load_teachers(paths: dict[str, str], role: str = "teacher") -> Teachers:
    """Read the teacher checkpoints named by CLI name (`DEFAULT_TEACHERS` keys); `role` names
    them in errors (the MoE's frozen experts load the same way).

    Every path is resolved before anything is loaded or compiled, so a missing teacher
    fails at once with a `CheckpointError` naming it and its path."""
    unknown = sorted(set(paths) - set(DEFAULT_TEACHERS))
    if unknown:
        raise ValueError(f"unknown {role} {', '.join(unknown)}; expected names from {', '.join(DEFAULT_TEACHERS)}")
    missing = sorted(set(DEFAULT_TEACHERS) - set(paths))
    if missing:
        raise ValueError(f"no checkpoint given for {role} {', '.join(missing)}")
    for name in KIND_NAMES:
        try:
            ckpt.resolve(paths[name])
        except ckpt.CheckpointError as e:
            raise ckpt.CheckpointError(f"{role} {name}: {e}") from None
    models, params, resolved = [], [], []
    for name in KIND_NAMES:
        try:
            model, p, restored = load_model(paths[name])
        except ckpt.CheckpointError as e:
            raise ckpt.CheckpointError(f"{role} {name}: {e}") from None
        models.append(model)
        params.append(p)
        resolved.append(str(restored.path))
    networks = {m.config for m in models}
    if len(networks) > 1:
        raise ckpt.CheckpointError(f"the {role}s' network configs differ ({', '.join(resolved)}); they must share one")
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
        stacked = jax.vmap(jax.vmap(lambda o: W.stack_first(o, network.frames)))(obs)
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
        states, obs = eval_layouts(cfg.world(), jax.random.split(jax.random.fold_in(key, i), n_draw))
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
