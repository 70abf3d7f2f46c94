"""Distillation's learner: KL(teacher || learner) over the 7 actions, Adam with a per-epoch
learning rate set from the host, one epoch per jitted call on a device-resident dataset
(padded to a size class, so the learner compiles once per class).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgrid.missions import MISSION_KIND
from train.distill_config import NUM_KINDS, DistillConfig
from train.distill_data import Dataset, actor_logits, mission_table, take
from train.network import ActorCritic, NetworkConfig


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
