"""The executor's policy over its actions: a categorical distribution given by logits.

What PPO, imitation and evaluation use of one (sample, log_prob, entropy, probs, mode), with the
conventions of distrax's `Categorical`, which this replaces: the logits are stored normalised
(log-softmax), samples are int32. distrax imports TensorFlow Probability, about a second of every
process start (each trainer, benchmark and test subprocess), for these few lines.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Categorical(NamedTuple):
    """A batch of categorical distributions over the last axis; a pytree, so jitted functions return it."""

    logits: jax.Array  # normalised: the log-probabilities

    @classmethod
    def from_logits(cls, logits: jax.Array) -> Categorical:
        return cls(jax.nn.log_softmax(logits, axis=-1))

    @property
    def probs(self) -> jax.Array:
        return jnp.exp(self.logits)

    def sample(self, *, seed: jax.Array) -> jax.Array:
        return jax.random.categorical(seed, self.logits, axis=-1).astype(jnp.int32)

    def log_prob(self, value: jax.Array) -> jax.Array:
        one_hot = jax.nn.one_hot(value, self.logits.shape[-1], dtype=self.logits.dtype)
        return jnp.sum(jnp.where(one_hot > 0, self.logits, 0.0), axis=-1)

    def entropy(self) -> jax.Array:
        p = jnp.exp(self.logits)
        return -jnp.sum(jnp.where(p > 0, p * self.logits, 0.0), axis=-1)

    def mode(self) -> jax.Array:
        return jnp.argmax(self.logits, axis=-1).astype(jnp.int32)
