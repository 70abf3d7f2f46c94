"""The executor's actor-critic network (SPEC A2, Part B 3), in flax linen.

    image (B, 4, 7, 7, 3) uint8 --/255--> (B, 7, 7, 12) -> conv 2x2 16 -> relu -> maxpool 2
                                          -> conv 2x2 32 -> relu -> conv 2x2 64 -> relu -> (B, 64)
    direction (B, 4, 4) one-hot  --------> flatten (B, 16) -> linear 16 (no activation)
    mission_id (B,) -> row of the mission table (55, 128): embedding 32x32 + GRU 128 over the
                       32 tokens of every mission string, final hidden state
    concat [direction 16, image 64, mission 128] = 208 -> actor [64, 64] tanh -> 7 logits
                                                       -> critic [64, 64] tanh -> value

Why a mission *table*: a 32-step GRU per sample costs about 25x the rest of the network,
but there are only 55 distinct missions (`jaxgrid.MISSION_TOKENS`), and the GRU output
depends on the parameters only. So the GRU runs once per forward call over the distinct
missions (all 55, or the few a task can produce) and samples gather their row by
`mission_id`. A rollout computes the table once for all its steps (`mission_table`), since
the parameters do not change within it; a gradient step recomputes it, so the GRU is
trained through the gather.

Initialisation follows the original (SB3 `ortho_init` overridden by its `init_weights`):
convolutions orthogonal with gain sqrt(2); every linear layer N(0, 1) with each output
unit's weight vector rescaled to unit L2 norm; biases zero; the embedding N(0, 1) and the
GRU U(+-1/sqrt(128)) as PyTorch's defaults. The GRU is PyTorch's (separate input and
hidden biases, gates r, z, n), which `GRUCell` in flax only matches up to merged biases.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid import MISSION_TOKENS, NUM_ACTIONS, NUM_MISSIONS
from jaxgrid.missions import VOCAB_SIZE
from jaxgrid.wrappers import StackedObservation

ALL_MISSIONS = np.arange(NUM_MISSIONS, dtype=np.int32)


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Layer sizes; stored with every checkpoint so a model can be rebuilt from it alone."""

    conv_features: tuple[int, int, int] = (16, 32, 64)
    direction_features: int = 16
    vocab_size: int = VOCAB_SIZE
    embed_dim: int = 32
    gru_features: int = 128
    hidden: tuple[int, ...] = (64, 64)
    num_actions: int = NUM_ACTIONS

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"unknown network config keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# --- initialisers --------------------------------------------------------------------


def unit_row_normal(key, shape, dtype=jnp.float32):
    """N(0, 1), then each output unit's incoming weights scaled to unit L2 norm (flax kernels are (in, out))."""
    w = jax.random.normal(key, shape, dtype)
    return w / jnp.linalg.norm(w.reshape(-1, shape[-1]), axis=0)


def symmetric_uniform(bound: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def dense(features: int, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, kernel_init=unit_row_normal, bias_init=nn.initializers.zeros, name=name)


# --- modules -------------------------------------------------------------------------


def _gru_scan(w_h, b_h, projected):
    """The recurrence over precomputed input projections (T, M, 3H) -> (final h, per-step residuals)."""
    h_dim = w_h.shape[0]

    def step(h, x):
        hh = h @ w_h + b_h
        r = jax.nn.sigmoid(x[:, :h_dim] + hh[:, :h_dim])
        z = jax.nn.sigmoid(x[:, h_dim : 2 * h_dim] + hh[:, h_dim : 2 * h_dim])
        hn = hh[:, 2 * h_dim :]
        n = jnp.tanh(x[:, 2 * h_dim :] + r * hn)
        return (1.0 - z) * n + z * h, (h, r, z, n, hn)

    h0 = jnp.zeros((projected.shape[1], h_dim), projected.dtype)
    # unrolled: the 32 small steps fuse (2-3x faster than a loop on XLA:CPU)
    return jax.lax.scan(step, h0, projected, unroll=True)


@jax.custom_vjp
def gru_recurrence(w_h, b_h, projected):
    """PyTorch's GRU recurrence: projected (T, M, 3H) = x_t W_i + b_i (gates r, z, n) -> final h (M, H).

    A hand-written backward (cuDNN style): the reverse loop only propagates dh and stores the
    gate gradients; the weight gradient is then one (H, T M) @ (T M, 3H) matmul, instead of
    T small accumulations inside the loop (about 2x faster for the 55 x 32-token table)."""
    return _gru_scan(w_h, b_h, projected)[0]


def _gru_fwd(w_h, b_h, projected):
    h, residuals = _gru_scan(w_h, b_h, projected)
    return h, (w_h, residuals)


def _gru_bwd(saved, dh):
    w_h, (h_prev, r, z, n, hn) = saved

    def step(dh, res):
        hp, r, z, n, hn = res
        da_n = dh * (1.0 - z) * (1.0 - n * n)
        da_z = dh * (hp - n) * z * (1.0 - z)
        da_r = da_n * hn * r * (1.0 - r)
        d_hh = jnp.concatenate([da_r, da_z, da_n * r], axis=-1)
        d_proj = jnp.concatenate([da_r, da_z, da_n], axis=-1)
        return dh * z + d_hh @ w_h.T, (d_hh, d_proj)

    _, (d_hh, d_proj) = jax.lax.scan(step, dh, (h_prev, r, z, n, hn), reverse=True)
    t, m, h_dim = h_prev.shape
    d_w_h = h_prev.reshape(t * m, h_dim).T @ d_hh.reshape(t * m, 3 * h_dim)
    return d_w_h, d_hh.sum(axis=(0, 1)), d_proj


gru_recurrence.defvjp(_gru_fwd, _gru_bwd)


class MissionGRU(nn.Module):
    """PyTorch-convention GRU over a batch of sequences; returns the final hidden state.

    inputs (M, L, E) float -> (M, features). The input projections of all L steps are one
    matmul; each step does one fused (features -> 3 features) hidden matmul.
    """

    features: int

    @nn.compact
    def __call__(self, inputs: jax.Array) -> jax.Array:
        h_dim = self.features
        init = symmetric_uniform(1.0 / math.sqrt(h_dim))
        w_i = self.param("w_i", init, (inputs.shape[-1], 3 * h_dim))
        b_i = self.param("b_i", init, (3 * h_dim,))
        w_h = self.param("w_h", init, (h_dim, 3 * h_dim))
        b_h = self.param("b_h", init, (3 * h_dim,))
        projected = jnp.swapaxes(inputs @ w_i + b_i, 0, 1)  # (L, M, 3H)
        return gru_recurrence(w_h, b_h, projected)


def _shift_matrix(width: int) -> np.ndarray:
    """S[dy, y_in, y_out] = 1 where y_in = y_out + dy: places a 2-wide kernel along a row."""
    s = np.zeros((2, width, width - 1), np.float32)
    for dy in range(2):
        s[dy, np.arange(width - 1) + dy, np.arange(width - 1)] = 1.0
    return s


class Conv2x2(nn.Module):
    """A 2x2, stride-1, VALID convolution computed as one matmul per pair of input rows.

    Same parameters as `nn.Conv(features, (2, 2))` (kernel (2, 2, in, out), bias). The kernel
    is laid out along a row as a banded (2 * W * C, (W - 1) * out) matrix, and each output row
    is [input row x, input row x + 1] @ that matrix. Why not XLA's convolution: on XLA:CPU its
    gradient inside a `scan` (the minibatch loop) is ~15x slower; and why not im2col: the
    row form reads contiguous (W * C)-wide slices instead of C-wide ones, ~25% faster for the
    whole encoder here despite its extra zero multiplies (3.5x for the 7-wide first layer).
    """

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2)), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        band = jnp.einsum("abco,bvw->avcwo", kernel, _shift_matrix(w)).reshape(2 * w * c, (w - 1) * self.features)
        rows = x.reshape(b, h, w * c)
        pairs = jnp.concatenate([rows[:, :-1], rows[:, 1:]], axis=-1)  # (b, h - 1, 2 w c)
        return (pairs @ band).reshape(b, h - 1, w - 1, self.features) + bias


def max_pool_2x2(x: jax.Array) -> jax.Array:
    """2x2 max pooling, stride 2 (floor), as the max of four strided views (a cheap gradient)."""
    h, w = x.shape[1] // 2 * 2, x.shape[2] // 2 * 2
    return jnp.maximum(
        jnp.maximum(x[:, 0:h:2, 0:w:2], x[:, 0:h:2, 1:w:2]), jnp.maximum(x[:, 1:h:2, 0:w:2], x[:, 1:h:2, 1:w:2])
    )


class ImageEncoder(nn.Module):
    """(B, frames, 7, 7, 3) uint8 -> (B, 64); frames x channels become the input channels, oldest first."""

    features: tuple[int, int, int]

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        b, f, w, h, c = image.shape
        x = jnp.transpose(image, (0, 2, 3, 1, 4)).reshape(b, w, h, f * c).astype(jnp.float32) / 255.0
        x = nn.relu(Conv2x2(self.features[0])(x))
        x = max_pool_2x2(x)
        x = nn.relu(Conv2x2(self.features[1])(x))
        x = nn.relu(Conv2x2(self.features[2])(x))
        return x.reshape(b, -1)


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x):
        for n in self.hidden:
            x = nn.tanh(dense(n)(x))
        return dense(self.out)(x)


class ActorCritic(nn.Module):
    """The executor. `__call__(obs, table)` -> (distrax.Categorical over 7 actions, value (B,)).

    `table` is `mission_table(ids)` computed with the same parameters; when omitted it is
    computed over all 55 missions inside the call (one GRU pass either way).
    """

    config: NetworkConfig = NetworkConfig()

    def setup(self):
        cfg = self.config
        self.image = ImageEncoder(cfg.conv_features)
        self.direction = dense(cfg.direction_features)
        self.embed = nn.Embed(cfg.vocab_size, cfg.embed_dim, embedding_init=nn.initializers.normal(1.0))
        self.gru = MissionGRU(cfg.gru_features)
        self.actor = MLP(cfg.hidden, cfg.num_actions)
        self.critic = MLP(cfg.hidden, 1)

    def mission_table(self, ids: np.ndarray = ALL_MISSIONS) -> jax.Array:
        """(55, gru_features): the GRU's final state for the missions `ids` (a static NumPy array), zero rows elsewhere."""
        ids = np.asarray(ids, np.int32)
        hidden = self.gru(self.embed(jnp.asarray(MISSION_TOKENS[ids])))
        return jnp.zeros((NUM_MISSIONS, self.config.gru_features), hidden.dtype).at[ids].set(hidden)

    def features(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """(B, 208) = [direction 16, image 64, mission 128]."""
        if table is None:
            table = self.mission_table()
        direction = self.direction(obs.direction.reshape(obs.direction.shape[0], -1).astype(jnp.float32))
        return jnp.concatenate([direction, self.image(obs.image), table[obs.mission_id]], axis=-1)

    def __call__(self, obs: StackedObservation, table: jax.Array | None = None):
        x = self.features(obs, table)
        return distrax.Categorical(logits=self.actor(x)), self.critic(x)[:, 0]

    def value(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """The critic alone (B,), for bootstrapping truncated episodes."""
        return self.critic(self.features(obs, table))[:, 0]


def dummy_obs(batch: int = 1) -> StackedObservation:
    """Zeros of the right shapes and dtypes, for `init` and shape tests."""
    return StackedObservation(
        image=jnp.zeros((batch, 4, 7, 7, 3), jnp.uint8),
        direction=jnp.zeros((batch, 4, 4), jnp.uint8),
        mission=jnp.zeros((batch, 32), jnp.int32),
        mission_id=jnp.zeros((batch,), jnp.int32),
    )


@functools.lru_cache(maxsize=None)
def _jitted_init(config: NetworkConfig):
    model = ActorCritic(config)
    return model, jax.jit(lambda key: model.init(key, dummy_obs(1))["params"])


def init_params(key: jax.Array, config: NetworkConfig = NetworkConfig()):
    """(model, params): fresh parameters (jitted and cached per config: eager init compiles op by op)."""
    model, init = _jitted_init(config)
    return model, init(key)


def param_count(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
