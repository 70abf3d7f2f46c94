"""The pure pieces of PPO (SB3's algorithm, SPEC Part B 4): the learning-rate schedule, the
minibatch shuffle, GAE, advantage normalisation, the clipped loss and the optimiser.

GAE runs over the rollout with truncated episodes bootstrapped by gamma * V(final obs);
the value prediction is clipped around the old value with the MSE on the clipped prediction
only; Adam (eps 1e-8) follows a linear learning-rate decay from lr_init to lr_final over the
run, constant within an update, as SB3 does. `hp` arguments are a `Hyperparams` (traced in
a population) or a `PPOConfig`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from train.ppo_config import Hyperparams, PPOConfig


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
    with a comparator call per comparison. Here each index sits in the low bits of one random
    uint32 and a single-operand sort, a native fast path, orders them (docs/PERFORMANCE.md,
    "The minibatch shuffle"). Equal random high bits keep their index order; each further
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
    instead of two in every step (docs/DESIGN.md, "PPO on a mesh")."""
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
