"""The executor's actor-critic network (SPEC A2, Part B 3), in flax linen: the architecture.

    image (B, 4, 7, 7, 3) uint8 --/255--> (B, 7, 7, 12) -> conv 2x2 16 -> relu -> maxpool 2
                                          -> conv 2x2 32 -> relu -> conv 2x2 64 -> relu -> (B, 64)
    direction (B, 4, 4) one-hot  --------> flatten (B, 16) -> linear 16 (no activation)
    (4 = `NetworkConfig.frames`, the paper's frame stack; a longer stack widens only the first conv
    and the direction layer's inputs, and `widen_frames` starts one from a shorter stack's parameters;
    `NetworkConfig.target_channel` adds a channel per cell, 1 where the mission's object is: `mark_target`)
    mission_id (B,) -> row of the mission table (55, 128): embedding 32x32 + GRU 128 over the
                       32 tokens of every mission string, final hidden state
    concat [direction 16, image 64, mission 128] = 208 -> actor [64, 64] tanh -> 7 logits
                                                       -> critic [64, 64] tanh -> value

The mission GRU runs once per forward call over the distinct missions, not per sample, and
samples gather their row of the resulting table by `mission_id` (why: docs/DESIGN.md, "The
mission table"); a rollout computes the table once for all its steps
(`mission_table`), a gradient step recomputes it, so the GRU is trained through the gather.
The GRU over the missions' prefix forest is `train/mission_gru.py`; the banded convolutions
and the fused first layer are `train/conv2x2.py`.

Initialisation follows the original (SB3 `ortho_init` overridden by its `init_weights`):
convolutions orthogonal with gain sqrt(2); every linear layer N(0, 1) with each output
unit's weight vector rescaled to unit L2 norm; biases zero; the embedding N(0, 1) and the
GRU U(+-1/sqrt(128)) as PyTorch's defaults. The GRU is PyTorch's (separate input and
hidden biases, gates r, z, n), which `GRUCell` in flax only matches up to merged biases.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid import MISSION_TOKENS, NUM_ACTIONS, NUM_MISSIONS
from jaxgrid.constants import DOOR_LOCKED, GOAL, NUM_COLOURS, OBJECT_NAMES
from jaxgrid.missions import MISSION_TARGET_COLOUR, MISSION_TARGET_TYPE, VOCAB_SIZE
from jaxgrid.wrappers import N_FRAMES, StackedObservation
from train.cli import config_field
from train.categorical import Categorical
from train.conv2x2 import Conv2x2
from train.mission_gru import MissionGRU, prefix_forest
from train.recurrent_core import CoreParams, core_sequence, core_step

ALL_MISSIONS = np.arange(NUM_MISSIONS, dtype=np.int32)

# What the first layer multiplies each cell's (type, colour, state) codes by. "pixel" is the paper's (SB3's image
# normalisation of the symbolic view), under which two colours differ by 1/255 in the input; "unit" brings each code
# to [0, 1]. The two are the same function class (a kernel rescaled per channel), trained at different speeds: Adam's
# steps are in weight units, so a channel scaled 50x larger moves the output 50x faster (docs/RESULTS.md, unpooled_f16's
# pickup failures). "colour-onehot" reads the colour as a one-hot over the 6 colours (type and state as "unit"): a
# colour code is a category, and telling one colour from its neighbours in a scalar code takes two units of a relu
# layer, where a one-hot makes "is it red" one weight. Per channel of one frame (after `encode_view`).
VIEW_SCALES = ("pixel", "unit", "colour-onehot")
_VIEW_CHANNEL_SCALE = {
    "pixel": (1 / 255, 1 / 255, 1 / 255),
    "unit": (1 / (len(OBJECT_NAMES) - 1), 1 / (NUM_COLOURS - 1), 1 / DOOR_LOCKED),
    "colour-onehot": (1 / (len(OBJECT_NAMES) - 1), *(1.0,) * NUM_COLOURS, 1 / DOOR_LOCKED),
}


# What the target channel's 1 reads as, per view scale: the type channel's largest code (10 / 255 under "pixel"), so
# that a fine-tune which adds the channel moves the first layer no faster through it than through the type.
_TARGET_SCALE = {"pixel": (len(OBJECT_NAMES) - 1) / 255, "unit": 1.0, "colour-onehot": 1.0}


# How the mission GRU runs over the 55 missions; the same function either way. "forest" computes each shared prefix
# once and unrolls the levels where missions branch (the fastest to run); "scan" runs every mission as its own
# sequence, one scanned GRU step: its gradient compiles about 4.5x faster and runs about 1.5x slower
# (docs/PERFORMANCE.md, "The mission GRU as one scan"), the choice for short runs and the tests.
MISSION_GRUS = ("forest", "scan")


def encode_view(image: jax.Array, view_scale: str) -> jax.Array:
    """The frame stack (..., 3) as the first layer reads it: as it is, or (..., 2 + 6) with the colour one-hot
    (type, red, green, blue, purple, yellow, grey, state) for "colour-onehot"; the dtype is kept (uint8 stays uint8)."""
    if view_scale != "colour-onehot":
        return image
    colour = image[..., 1:2] == jnp.arange(NUM_COLOURS, dtype=image.dtype)
    return jnp.concatenate([image[..., :1], colour.astype(image.dtype), image[..., 2:]], axis=-1)


def mark_target(image: jax.Array, mission_id: jax.Array) -> jax.Array:
    """(B, F, 7, 7, C) -> (B, F, 7, 7, C + 1): a last channel that is 1 on the cells holding the mission's object
    (its type and colour; any goal for "go to goal"), 0 elsewhere. A function of what the executor already sees
    (the view and its mission), computed where the first layer can use it: the paper's network meets the mission
    only after the convolutions, so it has to find the target by comparing codes it reads at 1/255 apart."""
    kind = jnp.asarray(MISSION_TARGET_TYPE, image.dtype)[mission_id][:, None, None, None]
    colour = jnp.asarray(MISSION_TARGET_COLOUR, image.dtype)[mission_id][:, None, None, None]
    here = (image[..., 0] == kind) & ((image[..., 1] == colour) | (kind == GOAL))
    return jnp.concatenate([image, here[..., None].astype(image.dtype)], axis=-1)


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Layer sizes; stored with every checkpoint so a model can be rebuilt from it alone."""

    conv_features: tuple[int, int, int] = config_field((16, 32, 64), "channels of the three 2x2 convolutions")
    direction_features: int = config_field(16, "width of the direction layer (over the stack's one-hot directions)")
    vocab_size: int = config_field(VOCAB_SIZE, "mission vocabulary size (the env's; not a choice)")
    embed_dim: int = config_field(32, "mission token embedding width")
    gru_features: int = config_field(128, "mission GRU width")
    hidden: tuple[int, ...] = config_field((64, 64), "hidden layer widths of the actor and of the critic")
    num_actions: int = config_field(NUM_ACTIONS, "actions (the env's; not a choice)")
    pool: bool = config_field(True, "max-pool after the first convolution (the paper's: the view ends as 1x1 x the "
                              "last channels); --no-network-pool keeps its resolution (4x4 x the last channels)")
    frames: int = config_field(N_FRAMES, "frames in the stack the executor sees, its memory (the paper: 4); "
                               "--init-from a shorter stack widens it (`widen_frames`)")
    view_scale: str = config_field("pixel", "how the first layer reads each cell's integer codes: pixel (the paper's, "
                                   "every code / 255), unit (type / 10, colour / 5, state / 2: each to [0, 1]) or "
                                   "colour-onehot (unit, with the colour one-hot); --init-from converts exactly "
                                   "(`rescale_view`; from colour-onehot to nothing else)",
                                   choices=VIEW_SCALES)  # fmt: skip
    mission_gru: str = config_field("forest", "how the mission GRU runs, the same function either way: forest (shared "
                                    "prefixes once: the fastest to run) or scan (each mission its own sequence: ~4.5x "
                                    "faster to compile, for short runs)", choices=MISSION_GRUS)  # fmt: skip
    core: int = config_field(0, "width of a GRU over time between the features and the heads, a memory beyond the "
                             "frame stack (train/recurrent_core.py); 0: none, the paper's. --init-from a network "
                             "without one adds it (`add_core`: zero weights into the heads, so it starts acting as "
                             "it did)")
    target_channel: bool = config_field(False, "a channel per cell of every frame, 1 where the mission's object is "
                                        "(`mark_target`): the mission read by the first layer, not only after the "
                                        "convolutions. --init-from a network without one adds it with zero weights "
                                        "(`add_target_channel`), so it starts acting as it did")

    def __post_init__(self):
        if self.frames < 1:
            raise ValueError(f"frames must be at least 1, got {self.frames}")
        if self.view_scale not in VIEW_SCALES:
            raise ValueError(f"view_scale must be one of {', '.join(VIEW_SCALES)}, got {self.view_scale!r}")
        if self.mission_gru not in MISSION_GRUS:
            raise ValueError(f"mission_gru must be one of {', '.join(MISSION_GRUS)}, got {self.mission_gru!r}")
        if self.core < 0:
            raise ValueError(f"core must be >= 0 (0: no recurrent core), got {self.core}")

    @property
    def features(self) -> int:
        """The width of [direction, image, mission], what the heads (and a core) read."""
        return self.direction_features + self.image_features + self.gru_features

    @property
    def image_features(self) -> int:
        """The image encoder's output width: 7x7 -> 6x6 -> (pooled 3x3) -> 2x2 -> 1x1, or 6x6 -> 5x5 -> 4x4."""
        return self.conv_features[-1] * (1 if self.pool else 16)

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


def dense(features: int, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, kernel_init=unit_row_normal, bias_init=nn.initializers.zeros, name=name)


# --- modules -------------------------------------------------------------------------


class ImageEncoder(nn.Module):
    """(B, frames, 7, 7, 3) uint8 -> (B, image features); frames x channels (after `encode_view`) become the input
    channels, oldest first."""

    features: tuple[int, int, int]
    pool: bool = True
    view_scale: str = "pixel"
    target_channel: bool = False

    @nn.compact
    def __call__(self, image: jax.Array, mission_id: jax.Array | None = None) -> jax.Array:
        frames = image.shape[1]
        image = encode_view(image, self.view_scale)
        if self.target_channel:
            image = mark_target(image, mission_id)
        if not jnp.issubdtype(image.dtype, jnp.integer):  # e.g. a float copy of the observation
            b, f, w, h, c = image.shape
            image = jnp.transpose(image, (0, 2, 3, 1, 4)).reshape(b, w, h, f * c)
        # the paper's one scale, or one per input channel (F x the encoding's channels, oldest frame first)
        if self.view_scale == "pixel" and not self.target_channel:
            scale = 1.0 / 255.0
        else:
            mark = (_TARGET_SCALE[self.view_scale],) if self.target_channel else ()
            scale = (*_VIEW_CHANNEL_SCALE[self.view_scale], *mark) * frames
        # relu and max commute: pooling first applies the relu to a quarter of the values
        x = Conv2x2(self.features[0], input_scale=scale, pool=self.pool)(image)
        if not self.pool:
            x = nn.relu(x)
        x = nn.relu(Conv2x2(self.features[1])(x))
        x = nn.relu(Conv2x2(self.features[2])(x))
        return x.reshape(x.shape[0], -1)


class DenseParams(nn.Module):
    """A dense layer's (kernel (in, out), bias) under `nn.Dense`'s names and this file's init,
    returned instead of applied, so that layers can be fused before the matmul."""

    in_features: int
    features: int

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        kernel = self.param("kernel", unit_row_normal, (self.in_features, self.features))
        return kernel, self.param("bias", nn.initializers.zeros, (self.features,))


class MLPParams(nn.Module):
    """The layers (Dense_0 ...) of an MLP `sizes[0]` -> ... -> `sizes[-1]`, tanh between them; see `mlp`."""

    sizes: tuple[int, ...]

    @nn.compact
    def __call__(self) -> list[tuple[jax.Array, jax.Array]]:
        return [DenseParams(a, b, name=f"Dense_{i}")() for i, (a, b) in enumerate(zip(self.sizes[:-1], self.sizes[1:]))]


def mlp(layers, first: jax.Array) -> jax.Array:
    """The MLP over `layers` [(kernel, bias)], given its first layer's pre-activation."""
    x = first
    for kernel, bias in layers[1:]:
        x = jnp.tanh(x) @ kernel + bias
    return x


def side_by_side(a, b):
    """Two MLPs of equal depth over the same input as one, their outputs concatenated: first layers side
    by side, deeper ones block-diagonal. Why: on XLA:CPU the actor's and critic's matmuls are small
    (64 wide), and one 128-wide matmul per layer costs less than two 64-wide ones and the sum of
    their input gradients; the zero blocks add no rounding (x * 0 = 0 exactly)."""
    fused = []
    for i, ((ka, ba), (kb, bb)) in enumerate(zip(a, b)):
        if i == 0:
            kernel = jnp.concatenate([ka, kb], axis=1)
        else:
            kernel = jnp.block([[ka, jnp.zeros((ka.shape[0], kb.shape[1]), ka.dtype)],
                                [jnp.zeros((kb.shape[0], ka.shape[1]), kb.dtype), kb]])
        fused.append((kernel, jnp.concatenate([ba, bb])))
    return fused


class ActorCritic(nn.Module):
    """The executor. `__call__(obs, table)` -> (`Categorical` over 7 actions, value (B,)).

    `table` is `mission_table(ids)` computed with the same parameters; when omitted it is
    computed over all 55 missions inside the call (one GRU pass either way).

    The heads read the features [direction, image, mission] through their first layer, computed
    by blocks: the mission block is applied to the 55-row table and the result gathered per
    sample ((55, 128) @ (128, 128) instead of (B, 128) @ (128, 128); the same numbers up to
    rounding), and the actor and critic run as one MLP (`side_by_side`).
    """

    config: NetworkConfig = NetworkConfig()

    def setup(self):
        cfg = self.config
        self.image = ImageEncoder(cfg.conv_features, cfg.pool, cfg.view_scale, cfg.target_channel)
        self.direction = dense(cfg.direction_features)
        self.embed = nn.Embed(cfg.vocab_size, cfg.embed_dim, embedding_init=nn.initializers.normal(1.0))
        self.gru = MissionGRU(cfg.gru_features)
        if cfg.core:
            self.core = CoreParams(cfg.features, cfg.core)
        self.actor = MLPParams((cfg.features + cfg.core, *cfg.hidden, cfg.num_actions))
        self.critic = MLPParams((cfg.features + cfg.core, *cfg.hidden, 1))

    def mission_table(self, ids: np.ndarray = ALL_MISSIONS, groups: int = 1, spread=None) -> jax.Array:
        """(55, gru_features): the GRU's final state for the missions `ids` (a static NumPy array), zero rows elsewhere.

        `groups` > 1 splits the missions into that many groups run as one batched GRU, and
        `spread` (a sharding constraint on the leading group axis) puts each group on its own
        device; see `PrefixForest`. The same numbers either way, up to rounding."""
        ids = np.asarray(ids, np.int32)
        tokens = MISSION_TOKENS[ids]
        forest = prefix_forest(tokens, groups, shared=self.config.mission_gru == "forest")
        hidden = self.gru(self.embed(jnp.asarray(tokens)), forest, spread)
        return jnp.zeros((NUM_MISSIONS, self.config.gru_features), hidden.dtype).at[ids].set(hidden)

    def _direction_image(self, obs: StackedObservation) -> tuple[jax.Array, jax.Array]:
        direction = self.direction(obs.direction.reshape(obs.direction.shape[0], -1).astype(jnp.float32))
        return direction, self.image(obs.image, obs.mission_id)

    def features(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """(B, 208) = [direction 16, image 64, mission 128], the heads' input, at the paper's sizes
        (the image's width is `NetworkConfig.image_features`)."""
        if table is None:
            table = self.mission_table()
        return jnp.concatenate([*self._direction_image(obs), table[obs.mission_id]], axis=-1)

    def _heads(self, layers, obs: StackedObservation, table: jax.Array | None) -> jax.Array:
        """The MLP `layers` over the features, its first layer by blocks (the mission block on the table)."""
        if table is None:
            table = self.mission_table()
        direction, image = self._direction_image(obs)
        kernel, bias = layers[0]
        n_dir, n_img = direction.shape[-1], image.shape[-1]
        first = (direction @ kernel[:n_dir] + image @ kernel[n_dir : n_dir + n_img]
                 + (table @ kernel[n_dir + n_img : self.config.features])[obs.mission_id] + bias)
        return mlp(layers, first)

    def _no_core(self):
        if self.config.core:
            raise ValueError("this network has a recurrent core: call `recurrent` or `sequence` with its memory")

    def __call__(self, obs: StackedObservation, table: jax.Array | None = None):
        self._no_core()
        out = self._heads(side_by_side(self.actor(), self.critic()), obs, table)
        return Categorical.from_logits(out[:, :-1]), out[:, -1]

    def _memory_heads(self, features: jax.Array, memory_out: jax.Array):
        """(Categorical, value) of the heads over [features, memory_out]."""
        layers, n = side_by_side(self.actor(), self.critic()), self.config.features
        kernel, bias = layers[0]
        out = mlp(layers, features @ kernel[:n] + memory_out @ kernel[n:] + bias)
        return Categorical.from_logits(out[:, :-1]), out[:, -1]

    def recurrent(self, obs: StackedObservation, memory: jax.Array, table: jax.Array | None = None):
        """One step of a network with a core: obs (B,), memory (B, core) -> (Categorical, value (B,), memory_out).
        The next step's memory is `recurrent_core.next_memory(memory_out, ended)`."""
        features = self.features(obs, table)
        memory_out = core_step(self.core(), memory, features)
        return (*self._memory_heads(features, memory_out), memory_out)

    def sequence(self, obs: StackedObservation, memory: jax.Array, ended: jax.Array, table: jax.Array | None = None):
        """A rollout of a network with a core: obs (T, B) leaves, memory (B, core) entering step 0, ended (T, B) ->
        (Categorical over (T x B,), values (T x B,)): `recurrent` step by step, the features computed in one batch."""
        t, b = ended.shape
        flat = jax.tree.map(lambda x: x.reshape((t * b,) + x.shape[2:]), obs)
        features = self.features(flat, table)
        memory_out = core_sequence(self.core(), memory, features.reshape(t, b, -1), ended)
        return self._memory_heads(features, memory_out.reshape(t * b, -1))

    def logits(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """The actor alone (B, 7), for distillation (the critic is not computed)."""
        self._no_core()
        return self._heads(self.actor(), obs, table)

    def value(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """The critic alone (B,), for bootstrapping truncated episodes."""
        self._no_core()
        return self._heads(self.critic(), obs, table)[:, 0]


def dummy_obs(batch: int = 1, frames: int = N_FRAMES) -> StackedObservation:
    """Zeros of the right shapes and dtypes, for `init` and shape tests."""
    return StackedObservation(
        image=jnp.zeros((batch, frames, 7, 7, 3), jnp.uint8),
        direction=jnp.zeros((batch, frames, 4), jnp.uint8),
        mission=jnp.zeros((batch, 32), jnp.int32),
        mission_id=jnp.zeros((batch,), jnp.int32),
    )


@functools.lru_cache(maxsize=None)
def _jitted_init(config: NetworkConfig):
    model = ActorCritic(config)
    if config.core:  # `recurrent` reaches every parameter, the core's too
        memory = jnp.zeros((1, config.core), jnp.float32)
        return model, jax.jit(lambda key: model.init(key, dummy_obs(1, config.frames), memory,
                                                     method=ActorCritic.recurrent)["params"])  # fmt: skip
    return model, jax.jit(lambda key: model.init(key, dummy_obs(1, config.frames))["params"])


def init_params(key: jax.Array, config: NetworkConfig = NetworkConfig()):
    """(model, params): fresh parameters (jitted and cached per config: eager init compiles op by op)."""
    model, init = _jitted_init(config)
    return model, init(key)


def widen_frames(params, from_frames: int, to_frames: int):
    """Parameters for a `to_frames` stack that act exactly as `params` (a `from_frames` network) do:
    the added, older frames get zero weights in the first convolution and the direction layer, so
    the wider network starts as the trained one and training can learn to use the longer memory."""
    if not 1 <= from_frames <= to_frames:
        raise ValueError(f"can only widen a frame stack (from {from_frames} to {to_frames} frames)")
    conv = params["image"]["Conv2x2_0"]["kernel"]  # (2, 2, frames * 3, out), oldest frame first
    direction = params["direction"]["kernel"]  # (frames * 4, out), oldest frame first
    channels, rows = conv.shape[2] // from_frames, direction.shape[0] // from_frames
    if conv.shape[2] != channels * from_frames or direction.shape[0] != rows * from_frames:
        raise ValueError(f"these parameters are not those of a {from_frames}-frame network")
    if to_frames == from_frames:
        return params
    added = to_frames - from_frames
    conv = jnp.concatenate([jnp.zeros(conv.shape[:2] + (added * channels, conv.shape[3]), conv.dtype), conv], axis=2)
    direction = jnp.concatenate([jnp.zeros((added * rows, direction.shape[1]), direction.dtype), direction])
    image = dict(params["image"], Conv2x2_0=dict(params["image"]["Conv2x2_0"], kernel=conv))
    return dict(params, image=image, direction=dict(params["direction"], kernel=direction))


def add_core(params, network: NetworkConfig, key: jax.Array):
    """Parameters for `network` (which has a core) that act exactly as `params` (the same network without
    one) do: a fresh core, and zero rows for its output in the heads' first layers, so training starts
    from the trained policy and learns what to remember (as `widen_frames` does for older frames)."""
    if not network.core or "core" in params:
        raise ValueError("add_core adds a recurrent core to the parameters of a network without one")
    fresh = init_params(key, network)[1]
    out = dict(params, core=fresh["core"])
    for head in ("actor", "critic"):
        first = params[head]["Dense_0"]
        zeros = jnp.zeros((network.core, first["kernel"].shape[1]), first["kernel"].dtype)
        out[head] = dict(params[head], Dense_0=dict(first, kernel=jnp.concatenate([first["kernel"], zeros])))
    return out


def add_target_channel(params, frames: int):
    """Parameters for a network with a target channel that act exactly as `params` (the same network without one,
    `frames` frames) do: a zero row for the channel in every frame of the first convolution."""
    conv = params["image"]["Conv2x2_0"]["kernel"]  # (2, 2, frames * channels, out), frame-major
    per_frame = conv.reshape(2, 2, frames, conv.shape[2] // frames, conv.shape[3])
    zeros = jnp.zeros(per_frame.shape[:3] + (1, conv.shape[3]), conv.dtype)
    conv = jnp.concatenate([per_frame, zeros], axis=3).reshape(2, 2, -1, conv.shape[3])
    return dict(params, image=dict(params["image"], Conv2x2_0=dict(params["image"]["Conv2x2_0"], kernel=conv)))


def rescale_view(params, from_scale: str, to_scale: str):
    """Parameters for a `to_scale` network that act exactly as `params` (a `from_scale` one) do: the first
    convolution's kernel rescaled per input channel, so that kernel x scale is unchanged. To "colour-onehot", the
    colour row w (read as w x code x scale) becomes one row per colour k, w x k x scale (what colour k contributed);
    from it, no exact conversion exists (a one-hot's weights need not be linear in the code), so that is an error."""
    if to_scale == from_scale:
        return params
    if from_scale == "colour-onehot":
        raise ValueError("a colour-onehot network cannot be converted to another view scale")
    src, dst = _VIEW_CHANNEL_SCALE[from_scale], _VIEW_CHANNEL_SCALE[to_scale]
    conv = params["image"]["Conv2x2_0"]["kernel"]  # (2, 2, frames * 3, out), frame-major
    frames = conv.reshape(2, 2, -1, len(src), conv.shape[3])  # (.., frame, channel, out)
    kind, colour, state = (frames[..., i, :] * src[i] for i in range(3))  # what one unit of each code adds
    if to_scale == "colour-onehot":  # rows (type, colour, state) -> (type, colour k = 0..5, state)
        rows = [kind / dst[0], *(colour * k for k in range(NUM_COLOURS)), state / dst[-1]]
    else:
        rows = [kind / dst[0], colour / dst[1], state / dst[2]]
    out = jnp.stack(rows, axis=3)
    conv = out.reshape(2, 2, -1, conv.shape[3]).astype(conv.dtype)
    return dict(params, image=dict(params["image"], Conv2x2_0=dict(params["image"]["Conv2x2_0"], kernel=conv)))


def param_count(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
