"""The executor's memory over time (`NetworkConfig.core`): a GRU between the features and the heads.

A frame stack remembers the last F views as pixels, and the network must integrate them from
egocentric frames; the committed executors use what is in the stack's older frames far worse
than what is in the newest (docs/RESULTS.md, "Where the network is the limit"). A recurrent
core is the other way to remember: one state per env, updated from each step's features and
reset where an episode ends, as in PureJaxRL's recurrent PPO.

    memory_out = gru(memory_in, features_t)          the heads read [features_t, memory_out]
    memory_in of step t + 1 = 0 if step t ended its episode else memory_out

The GRU is PyTorch's (gates r, z, n; separate input and hidden biases), like the mission GRU.
Pure functions over an explicit parameter tuple, so `scan` runs them (flax submodules cannot be
called inside a `jax.lax.scan`).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from train.mission_gru import symmetric_uniform


class CoreParams(nn.Module):
    """The core's (w_i (in, 3H), b_i (3H,), w_h (H, 3H), b_h (3H,)), PyTorch's initialisation, returned unapplied."""

    in_features: int
    features: int

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        init = symmetric_uniform(1.0 / math.sqrt(self.features))
        h3 = 3 * self.features
        return (self.param("w_i", init, (self.in_features, h3)), self.param("b_i", init, (h3,)),
                self.param("w_h", init, (self.features, h3)), self.param("b_h", init, (h3,)))  # fmt: skip


def gru_cell(params, memory: jax.Array, projected: jax.Array) -> jax.Array:
    """One step: memory (B, H) and the projected input x @ w_i + b_i (B, 3H) -> the new memory (B, H)."""
    _, _, w_h, b_h = params
    h = memory.shape[-1]
    hh = memory @ w_h + b_h
    r = jax.nn.sigmoid(projected[..., :h] + hh[..., :h])
    z = jax.nn.sigmoid(projected[..., h : 2 * h] + hh[..., h : 2 * h])
    n = jnp.tanh(projected[..., 2 * h :] + r * hh[..., 2 * h :])
    return (1.0 - z) * n + z * memory


def core_step(params, memory: jax.Array, features: jax.Array) -> jax.Array:
    """memory (B, H), features (B, D) -> memory_out (B, H)."""
    w_i, b_i, _, _ = params
    return gru_cell(params, memory, features @ w_i + b_i)


def core_sequence(params, memory: jax.Array, features: jax.Array, ended: jax.Array) -> jax.Array:
    """The core over a rollout: memory (B, H) entering step 0, features (T, B, D), ended (T, B) bool
    (step t ended its episode, so step t + 1 starts from zero memory) -> memory_out of every step (T, B, H).
    The input projection is one matmul over all T x B steps; only the hidden recurrence is scanned."""
    w_i, b_i, _, _ = params
    projected = features @ w_i + b_i

    def step(m, inputs):
        x, done = inputs
        out = gru_cell(params, m, x)
        return next_memory(out, done), out

    return jax.lax.scan(step, memory, (projected, ended))[1]


def next_memory(memory_out: jax.Array, ended: jax.Array) -> jax.Array:
    """The memory the next step starts from: zero where this step ended an episode."""
    return jnp.where(ended[:, None], 0.0, memory_out)
