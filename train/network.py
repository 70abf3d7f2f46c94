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

        def step(h, x):
            hh = h @ w_h + b_h
            r = jax.nn.sigmoid(x[:, :h_dim] + hh[:, :h_dim])
            z = jax.nn.sigmoid(x[:, h_dim : 2 * h_dim] + hh[:, h_dim : 2 * h_dim])
            n = jnp.tanh(x[:, 2 * h_dim :] + r * hh[:, 2 * h_dim :])
            return (1.0 - z) * n + z * h, None

        h0 = jnp.zeros((inputs.shape[0], h_dim), inputs.dtype)
        h, _ = jax.lax.scan(step, h0, projected)
        return h


class Conv2x2(nn.Module):
    """A 2x2, stride-1, VALID convolution as patches @ kernel.

    Same parameters as `nn.Conv(features, (2, 2))` (kernel (2, 2, in, out), bias), computed as
    one matmul on the four shifted views: on XLA:CPU the native convolution's gradient
    inside a `scan` (the minibatch loop) is ~15x slower than this."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2)), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        h, w = x.shape[1] - 1, x.shape[2] - 1
        patches = jnp.concatenate([x[:, i : i + h, j : j + w, :] for i in (0, 1) for j in (0, 1)], axis=-1)
        return patches @ kernel.reshape(4 * c, self.features) + bias


def max_pool_2x2(x: jax.Array) -> jax.Array:
    b, h, w, c = x.shape
    return x[:, : h // 2 * 2, : w // 2 * 2].reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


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
