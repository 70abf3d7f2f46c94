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
trained through the gather. Within the table, missions that start alike ("go to the ",
"pick up ") share their GRU states up to where they differ: the GRU runs over the tree of
distinct prefixes (`prefix_tree`: 1,177 states for the 55 x 32 tokens, a third fewer), with
exactly the per-mission result.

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


@dataclasses.dataclass(frozen=True, eq=False)
class PrefixTree:
    """Which token prefixes a batch of sequences (M, L) shares: the GRU state after a prefix
    depends on the prefix only, so each distinct prefix is computed once.

    Level t holds the distinct prefixes of length t + 1, lexicographically sorted, as nodes
    `offsets[t]:offsets[t + 1]` of the flat node arrays. `parents[t]` (n_t,) indexes each
    node's prefix one token shorter in level t - 1 (None where that is the identity, as in
    every level where no two sequences still share a prefix); `node_row` / `node_step` (N,)
    locate one sequence element holding each node's last token; `leaf` (M,) is each sequence's
    node in the last level. Built by `prefix_tree`, cached per token array, compared by identity.
    """

    parents: tuple[np.ndarray | None, ...]
    offsets: tuple[int, ...]
    node_row: np.ndarray
    node_step: np.ndarray
    leaf: np.ndarray

    @property
    def num_nodes(self) -> int:
        return self.offsets[-1]


@functools.lru_cache(maxsize=None)
def _prefix_tree(tokens_bytes: bytes, shape: tuple[int, int]) -> PrefixTree:
    tokens = np.frombuffer(tokens_bytes, np.int64).reshape(shape)
    m, length = shape
    parents, offsets, rows, steps = [], [0], [], []
    prev_inverse = np.zeros(m, np.int64)  # every sequence starts at the root
    for t in range(length):
        keys = np.stack([prev_inverse, tokens[:, t]], axis=1)  # (parent node, token) names a prefix
        uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        parent = uniq[:, 0].astype(np.int32)
        identity = t > 0 and parent.size == offsets[-1] - offsets[-2] and np.array_equal(parent, np.arange(parent.size))
        parents.append(None if identity else parent)
        offsets.append(offsets[-1] + uniq.shape[0])
        rows.append(first)
        steps.append(np.full(first.size, t))
        prev_inverse = inverse.reshape(-1)
    return PrefixTree(
        tuple(parents), tuple(offsets), np.concatenate(rows).astype(np.int32), np.concatenate(steps).astype(np.int32),
        prev_inverse.astype(np.int32),
    )


def prefix_tree(tokens: np.ndarray) -> PrefixTree:
    """The `PrefixTree` of integer token sequences (M, L) (a static NumPy array)."""
    tokens = np.ascontiguousarray(tokens, np.int64)
    if tokens.ndim != 2:
        raise ValueError(f"prefix_tree expects (sequences, length) tokens, got shape {tokens.shape}")
    return _prefix_tree(tokens.tobytes(), tokens.shape)


def _chain_tokens(m: int, length: int) -> np.ndarray:
    return np.arange(m)[:, None] * np.ones((1, length), np.int64)


def chain_tree(m: int, length: int) -> PrefixTree:
    """The tree of M sequences that share nothing (each is its own chain of `length` nodes)."""
    return prefix_tree(_chain_tokens(m, length))


def chain_forest(m: int, length: int) -> PrefixForest:
    """`chain_tree` as a one-group forest."""
    return prefix_forest(_chain_tokens(m, length))


@dataclasses.dataclass(frozen=True, eq=False)
class PrefixForest:
    """`PrefixTree`s of G groups of sequences, padded to common level sizes, so that one batched
    recurrence runs them all; with the group axis sharded over a mesh, each device runs its own
    group's GRU (the GRU is latency-bound and was computed in full on every device).

    Level t holds `offsets[t]:offsets[t + 1]` nodes per group (the largest group's count; the
    others are padded). `parents[t]` (G, n_t) indexes each node's parent in level t - 1, or is
    None where that is the identity in every group. `node_row` / `node_step` (G, N) locate each
    node's token in the (M, L) sequences (padded nodes read a real one; their states are never
    used). `child_sum[t]` (G, n_{t-1}, n_t) and `leaf_sum` (G, n_last, S) are the 0/1 matrices of
    the backward's sums over each node's real children and over the sequences ending in it;
    `row_group` / `row_slot` (M,) place each sequence among its group's S slots. Built by
    `prefix_forest`, cached per token array and group count, compared by identity.
    """

    parents: tuple[np.ndarray | None, ...]
    offsets: tuple[int, ...]
    node_row: np.ndarray
    node_step: np.ndarray
    leaf: np.ndarray
    child_sum: tuple[np.ndarray | None, ...]
    leaf_sum: np.ndarray
    row_group: np.ndarray
    row_slot: np.ndarray

    @property
    def groups(self) -> int:
        return self.node_row.shape[0]


@functools.lru_cache(maxsize=None)
def _prefix_forest(tokens_bytes: bytes, shape: tuple[int, int], groups: int) -> PrefixForest:
    tokens = np.frombuffer(tokens_bytes, np.int64).reshape(shape)
    m, length = shape
    # contiguous runs of the sorted sequences: shared prefixes stay within a group
    members = np.array_split(np.lexsort(tokens.T[::-1]), groups)
    trees = [prefix_tree(tokens[rows]) for rows in members]
    sizes = np.array([np.diff(t.offsets) for t in trees])  # (G, L)
    n = sizes.max(axis=0)
    offsets = (0, *np.cumsum(n).tolist())
    slots = max(len(rows) for rows in members)
    parents, child_sum = [], []
    node_row = np.zeros((groups, offsets[-1]), np.int32)
    node_step = np.zeros((groups, offsets[-1]), np.int32)
    for t in range(length):
        par = np.zeros((groups, n[t]), np.int32)
        real = np.arange(n[t])[None, :] < sizes[:, t : t + 1]  # (G, n_t)
        for g, (tree, rows) in enumerate(zip(trees, members)):
            k = sizes[g, t]
            par[g, :k] = np.arange(k) if tree.parents[t] is None else tree.parents[t]
            sl = slice(offsets[t], offsets[t] + k)
            node_row[g, sl] = rows[tree.node_row[tree.offsets[t] : tree.offsets[t + 1]]]
            node_row[g, offsets[t] + k : offsets[t + 1]] = rows[0]
            node_step[g, offsets[t] : offsets[t + 1]] = t
        identity = t > 0 and n[t] == n[t - 1] and all(trees[g].parents[t] is None for g in range(groups))
        parents.append(None if identity else par)
        child_sum.append(
            None if identity or t == 0
            else ((np.arange(n[t - 1])[None, :, None] == par[:, None, :]) & real[:, None, :]).astype(np.float32)
        )
    leaf = np.zeros((groups, slots), np.int32)
    row_group = np.zeros(m, np.int32)
    row_slot = np.zeros(m, np.int32)
    for g, (tree, rows) in enumerate(zip(trees, members)):
        leaf[g, : len(rows)] = tree.leaf
        row_group[rows], row_slot[rows] = g, np.arange(len(rows))
    real_slot = np.arange(slots)[None, :] < np.array([len(r) for r in members])[:, None]
    leaf_sum = ((np.arange(n[-1])[None, :, None] == leaf[:, None, :]) & real_slot[:, None, :]).astype(np.float32)
    return PrefixForest(
        tuple(parents), offsets, node_row, node_step, leaf, tuple(child_sum), leaf_sum, row_group, row_slot
    )


def prefix_forest(tokens: np.ndarray, groups: int = 1) -> PrefixForest:
    """The `PrefixForest` of integer token sequences (M, L) (a static NumPy array) split into
    `groups` groups (contiguous in sorted order); `groups=1` is the `prefix_tree` of them all."""
    tokens = np.ascontiguousarray(tokens, np.int64)
    if tokens.ndim != 2:
        raise ValueError(f"prefix_forest expects (sequences, length) tokens, got shape {tokens.shape}")
    if not 1 <= groups <= tokens.shape[0]:
        raise ValueError(f"cannot split {tokens.shape[0]} sequences into {groups} groups")
    return _prefix_forest(tokens.tobytes(), tokens.shape, groups)


def _parent_states(h, parent):
    """(G, n_{t-1}, H) states -> (G, n_t, H) of each node's parent."""
    return h if parent is None else jnp.take_along_axis(h, parent[:, :, None], axis=1)


def _rows_matmul(x, w):
    """(G, n, K) @ (K, O) as one (G * n, K) matmul."""
    g, n, k = x.shape
    return (x.reshape(g * n, k) @ w).reshape(g, n, w.shape[-1])


def _forest_gru_forward(forest: PrefixForest, w_h, b_h, projected):
    """PyTorch's GRU over the forest: projected (G, N, 3H) = x W_i + b_i per node ->
    (final states per slot (G, S, H), residuals)."""
    h_dim = w_h.shape[0]
    h = None  # the root's state is zero
    saved = []
    for t, parent in enumerate(forest.parents):
        x = projected[:, forest.offsets[t] : forest.offsets[t + 1]]
        hp = jnp.zeros(x.shape[:2] + (h_dim,), x.dtype) if h is None else _parent_states(h, parent)
        hh = _rows_matmul(hp, w_h) + b_h
        r = jax.nn.sigmoid(x[..., :h_dim] + hh[..., :h_dim])
        z = jax.nn.sigmoid(x[..., h_dim : 2 * h_dim] + hh[..., h_dim : 2 * h_dim])
        hn = hh[..., 2 * h_dim :]
        n = jnp.tanh(x[..., 2 * h_dim :] + r * hn)
        h = (1.0 - z) * n + z * hp
        saved.append((hp, r, z, n, hn))
    residuals = tuple(jnp.concatenate(parts, axis=1) for parts in zip(*saved))  # each (G, N, .)
    return _parent_states(h, forest.leaf), residuals


@functools.lru_cache(maxsize=None)
def forest_gru_recurrence(forest: PrefixForest):
    """f(w_h, b_h, projected (G, N, 3H)) -> final states per slot (G, S, H), with a hand-written backward.

    The backward (cuDNN style) walks the levels in reverse, only propagating dh (summed into
    each parent over its children, as a matmul with `child_sum`, not a scatter) and keeping
    the gate gradients; the weight gradient is then one (H, G N) @ (G N, 3H) matmul instead of
    one small accumulation per level. The python loops unroll: the small per-level steps fuse
    (2-3x faster than a scan on XLA:CPU)."""

    @jax.custom_vjp
    def f(w_h, b_h, projected):
        return _forest_gru_forward(forest, w_h, b_h, projected)[0]

    def fwd(w_h, b_h, projected):
        out, residuals = _forest_gru_forward(forest, w_h, b_h, projected)
        return out, (w_h, residuals)

    def bwd(saved, d_out):
        w_h, (hp_all, r_all, z_all, n_all, hn_all) = saved
        dh = jnp.einsum("gns,gsh->gnh", forest.leaf_sum, d_out)
        d_hh_parts, d_proj_parts = [], []
        for t in reversed(range(len(forest.parents))):
            sl = slice(forest.offsets[t], forest.offsets[t + 1])
            hp, r, z, n, hn = hp_all[:, sl], r_all[:, sl], z_all[:, sl], n_all[:, sl], hn_all[:, sl]
            da_n = dh * (1.0 - z) * (1.0 - n * n)
            da_z = dh * (hp - n) * z * (1.0 - z)
            da_r = da_n * hn * r * (1.0 - r)
            d_hh = jnp.concatenate([da_r, da_z, da_n * r], axis=-1)
            d_hh_parts.append(d_hh)
            d_proj_parts.append(jnp.concatenate([da_r, da_z, da_n], axis=-1))
            if t > 0:
                d_hp = dh * z + _rows_matmul(d_hh, w_h.T)
                dh = d_hp if forest.child_sum[t] is None else jnp.einsum("gpc,gch->gph", forest.child_sum[t], d_hp)
        d_hh_all = jnp.concatenate(d_hh_parts[::-1], axis=1)
        h_dim = hp_all.shape[-1]
        d_w_h = hp_all.reshape(-1, h_dim).T @ d_hh_all.reshape(-1, 3 * h_dim)
        return d_w_h, d_hh_all.sum(axis=(0, 1)), jnp.concatenate(d_proj_parts[::-1], axis=1)

    f.defvjp(fwd, bwd)
    return f


class MissionGRU(nn.Module):
    """PyTorch-convention GRU over a batch of sequences; returns the final hidden state.

    inputs (M, L, E) float -> (M, features). With `forest` (a `prefix_forest` of the tokens
    the inputs embed), each distinct prefix is computed once, per group; without, every
    sequence is its own chain. `spread` (optional, e.g. a sharding constraint) is applied to
    the group-major node inputs and states: it places each group on its own device. The input
    projections of all nodes are one matmul; each level does one fused (features -> 3
    features) hidden matmul.
    """

    features: int

    @nn.compact
    def __call__(self, inputs: jax.Array, forest: PrefixForest | None = None, spread=None) -> jax.Array:
        h_dim = self.features
        init = symmetric_uniform(1.0 / math.sqrt(h_dim))
        w_i = self.param("w_i", init, (inputs.shape[-1], 3 * h_dim))
        b_i = self.param("b_i", init, (3 * h_dim,))
        w_h = self.param("w_h", init, (h_dim, 3 * h_dim))
        b_h = self.param("b_h", init, (3 * h_dim,))
        if forest is None:
            forest = chain_forest(*inputs.shape[:2])
        spread = spread or (lambda x: x)
        nodes = spread(inputs[forest.node_row, forest.node_step])  # (G, N, E): each node's own token
        hidden = spread(forest_gru_recurrence(forest)(w_h, b_h, _rows_matmul(nodes, w_i) + b_i))  # (G, S, H)
        return hidden[forest.row_group, forest.row_slot]


def _shift_matrix(width: int) -> np.ndarray:
    """S[dy, y_in, y_out] = 1 where y_in = y_out + dy: places a 2-wide kernel along a row."""
    s = np.zeros((2, width, width - 1), np.float32)
    for dy in range(2):
        s[dy, np.arange(width - 1) + dy, np.arange(width - 1)] = 1.0
    return s


def _band(kernel: jax.Array, width: int) -> jax.Array:
    """The (2, 2, C, O) kernel laid out along a row: a banded (2 * W * C, (W - 1) * O) matrix."""
    c, o = kernel.shape[2:]
    return jnp.einsum("abco,bvw->avcwo", kernel, _shift_matrix(width)).reshape(2 * width * c, (width - 1) * o)


def _row_pairs(x: jax.Array) -> jax.Array:
    """(B, H, W, C) -> (B, H - 1, 2 W C): each row next to the row below it."""
    b, h, w, c = x.shape
    rows = x.reshape(b, h, w * c)
    return jnp.concatenate([rows[:, :-1], rows[:, 1:]], axis=-1)


def _frame_band(kernel: jax.Array, frames: int, width: int) -> jax.Array:
    """`_band` for row pairs laid out (frame, row, position, channel): (F * 2 * W * C, (W - 1) * O)."""
    _, _, fc, o = kernel.shape
    k = kernel.reshape(2, 2, frames, fc // frames, o)
    return jnp.einsum("abfco,bvw->favcwo", k, _shift_matrix(width)).reshape(frames * 2 * width * (fc // frames), -1)


def _column_blocks(width: int) -> int:
    """How many blocks of output columns the frame-stack convolution computes apart: pairs of
    columns where the output width (width - 1) is even (3 for the 7-wide view), else one block."""
    return (width - 1) // 2 if (width - 1) % 2 == 0 else 1


def _frame_pairs(image: jax.Array, blocks: int) -> jax.Array:
    """(B, F, H, W, C) -> (B (H - 1) blocks, F * 2 * (W' + 1) * C), W' = (W - 1) / blocks: for
    each output row y and each block of W' output columns, rows y and y + 1 of every frame over
    the W' + 1 input columns that block reads, no transpose (slices of the observation)."""
    b, f, h, w, c = image.shape
    wo = (w - 1) // blocks
    parts = [image[:, :, y : y + 2, k * wo : k * wo + wo + 1] for y in range(h - 1) for k in range(blocks)]
    return jnp.stack(parts, axis=1).reshape(b * (h - 1) * blocks, f * 2 * (wo + 1) * c)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def frame_stack_conv2x2(image: jax.Array, kernel: jax.Array, scale: float) -> jax.Array:
    """The banded 2x2 convolution of the integer frame stack (B, F, H, W, C) whose values
    stand for value x `scale`, with the F x C channels of `Conv2x2` (oldest frame first).

    For the first layer, whose input is the uint8 observation: the row pairs are taken
    straight from the stacked frames (the kernel, not the image, is rearranged) and stay
    uint8 until the matmul reads them; the scale is applied to the small output. The output
    columns are computed in blocks (`_column_blocks`: three blocks of two for the 7-wide view),
    each from only the input columns it reads: a (72, 32) band instead of one (168, 96) whose
    entries are mostly zero (2.3x fewer multiplies; with the pool, the layer's forward and
    backward measured x1.5 faster at 2,048 samples). The backward computes the kernel
    gradient only (the image has none), as pairs^T @ dy. On XLA:CPU this layer is bound by
    memory traffic (README, Throughput)."""
    b, f, h, w, c = image.shape
    blocks = _column_blocks(w)
    wo = (w - 1) // blocks
    out = (_frame_pairs(image, blocks).astype(jnp.float32) @ _frame_band(kernel, f, wo + 1)) * scale
    # rows (b, y, block), columns (column within the block, o): the output's (b, y, x, o) order
    return out.reshape(b, h - 1, w - 1, kernel.shape[-1])


def _frame_conv_fwd(image, kernel, scale):
    return frame_stack_conv2x2(image, kernel, scale), image


def _frame_kernel_grad(image, dy, scale):
    """The kernel gradient (2, 2, F * C, O) of `frame_stack_conv2x2` for the output gradient dy (B, H-1, W-1, O)."""
    b, f, h, w, c = image.shape
    o = dy.shape[-1]
    blocks = _column_blocks(w)
    wo = (w - 1) // blocks
    pairs_t = _frame_pairs(image, blocks).T.astype(jnp.float32)
    d_band = pairs_t @ (dy.reshape(b * (h - 1) * blocks, wo * o) * scale)
    d_kernel = jnp.einsum("favcwo,bvw->abfco", d_band.reshape(f, 2, wo + 1, c, wo, o), _shift_matrix(wo + 1))
    return d_kernel.reshape(2, 2, f * c, o)


def _frame_conv_bwd(scale, image, dy):
    return np.zeros(image.shape, jax.dtypes.float0), _frame_kernel_grad(image, dy, scale)


frame_stack_conv2x2.defvjp(_frame_conv_fwd, _frame_conv_bwd)


def _pool_windows(y: jax.Array) -> jax.Array:
    """(B, H, W, O) -> (B, H // 2, 2, W // 2, 2, O): the 2x2 pooling windows (floor), as a reshape."""
    b, h, w, o = y.shape
    return y[:, : h // 2 * 2, : w // 2 * 2].reshape(b, h // 2, 2, w // 2, 2, o)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def frame_stack_conv_pool(image: jax.Array, kernel: jax.Array, bias: jax.Array, scale: float) -> jax.Array:
    """relu(max_pool_2x2(`frame_stack_conv2x2`(image, kernel, scale) + bias)): the first layer, fused.

    Why by hand: autodiff of the pool is four strided scatters of the gradient summed into
    the (B, 6, 6, O) conv output, several passes over it on XLA:CPU; here the backward is one
    pass, routing each pooled gradient to the window's maxima, then the kernel gradient.
    Ties (windows whose 2x2 input patches are the same, e.g. four wall cells) share the
    gradient equally; equal patches contribute equally to the kernel gradient, so any
    split gives the same result."""
    return _conv_pool_fwd(image, kernel, bias, scale)[0]


def _conv_pool_fwd(image, kernel, bias, scale):
    conv = frame_stack_conv2x2(image, kernel, scale)
    windows = _pool_windows(conv)
    pooled = windows.max(axis=(2, 4))
    # max commutes with adding a per-channel bias (exactly: rounding is monotonic): pool first
    out = nn.relu(pooled + bias)
    return out, (image, windows, pooled, out)


def _conv_pool_bwd(scale, saved, d_out):
    image, windows, pooled, out = saved
    conv_shape = (image.shape[0], image.shape[2] - 1, image.shape[3] - 1, out.shape[-1])
    d = jnp.where(out > 0, d_out, 0.0)
    at_max = windows == pooled[:, :, None, :, None, :]
    share = d / at_max.sum(axis=(2, 4))
    d_windows = jnp.where(at_max, share[:, :, None, :, None, :], 0.0)
    b, hp, _, wp, _, o = d_windows.shape
    d_conv = d_windows.reshape(b, 2 * hp, 2 * wp, o)
    if d_conv.shape != conv_shape:  # an odd conv output: the last row / column is in no window
        d_conv = jnp.pad(d_conv, ((0, 0), (0, conv_shape[1] - 2 * hp), (0, conv_shape[2] - 2 * wp), (0, 0)))
    return np.zeros(image.shape, jax.dtypes.float0), _frame_kernel_grad(image, d_conv, scale), d.sum(axis=(0, 1, 2))


frame_stack_conv_pool.defvjp(_conv_pool_fwd, _conv_pool_bwd)


class Conv2x2(nn.Module):
    """A 2x2, stride-1, VALID convolution computed as one matmul per pair of input rows.

    Same parameters as `nn.Conv(features, (2, 2))` (kernel (2, 2, in, out), bias). The kernel
    is laid out along a row as a banded (2 * W * C, (W - 1) * out) matrix, and each output row
    is [input row x, input row x + 1] @ that matrix. Why not XLA's convolution: on XLA:CPU its
    gradient inside a `scan` (the minibatch loop) is ~15x slower; and why not im2col: the
    row form reads contiguous (W * C)-wide slices instead of C-wide ones, ~25% faster for the
    whole encoder here despite its extra zero multiplies (the 7-wide first layer, where they
    were 3.5x, now runs in blocks of columns: `frame_stack_conv2x2`). Input: (B, H, W, C)
    floats, or the integer frame stack (B, F, H, W, C') whose channels are the F x C' (oldest
    frame first), read as its values x `input_scale` (the observation, through
    `frame_stack_conv2x2`). With `pool`, the output is relu(max_pool_2x2(conv + bias)), the
    first layer's (`frame_stack_conv_pool` for the frame stack).
    """

    features: int
    input_scale: float = 1.0
    pool: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        frames = x.ndim == 5
        b, h, w, c = (x.shape[0], *x.shape[2:4], x.shape[1] * x.shape[4]) if frames else x.shape
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2)), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if frames:
            if not jnp.issubdtype(x.dtype, jnp.integer):
                raise TypeError(f"a frame-stack input must be integer (the observation), got {x.dtype}")
            if self.pool:
                return frame_stack_conv_pool(x, kernel, bias, self.input_scale)
            return frame_stack_conv2x2(x, kernel, self.input_scale) + bias
        out = (_row_pairs(x * self.input_scale) @ _band(kernel, w)).reshape(b, h - 1, w - 1, self.features) + bias
        return nn.relu(max_pool_2x2(out)) if self.pool else out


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
        if not jnp.issubdtype(image.dtype, jnp.integer):  # e.g. a float copy of the observation
            b, f, w, h, c = image.shape
            image = jnp.transpose(image, (0, 2, 3, 1, 4)).reshape(b, w, h, f * c)
        # relu and max commute: pooling first applies the relu to a quarter of the values
        x = Conv2x2(self.features[0], input_scale=1.0 / 255.0, pool=True)(image)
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
    """The executor. `__call__(obs, table)` -> (distrax.Categorical over 7 actions, value (B,)).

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
        self.image = ImageEncoder(cfg.conv_features)
        self.direction = dense(cfg.direction_features)
        self.embed = nn.Embed(cfg.vocab_size, cfg.embed_dim, embedding_init=nn.initializers.normal(1.0))
        self.gru = MissionGRU(cfg.gru_features)
        n_features = cfg.direction_features + cfg.conv_features[-1] + cfg.gru_features
        self.actor = MLPParams((n_features, *cfg.hidden, cfg.num_actions))
        self.critic = MLPParams((n_features, *cfg.hidden, 1))

    def mission_table(self, ids: np.ndarray = ALL_MISSIONS, groups: int = 1, spread=None) -> jax.Array:
        """(55, gru_features): the GRU's final state for the missions `ids` (a static NumPy array), zero rows elsewhere.

        `groups` > 1 splits the missions into that many groups run as one batched GRU, and
        `spread` (a sharding constraint on the leading group axis) puts each group on its own
        device; see `PrefixForest`. The same numbers either way, up to rounding."""
        ids = np.asarray(ids, np.int32)
        tokens = MISSION_TOKENS[ids]
        hidden = self.gru(self.embed(jnp.asarray(tokens)), prefix_forest(tokens, groups), spread)
        return jnp.zeros((NUM_MISSIONS, self.config.gru_features), hidden.dtype).at[ids].set(hidden)

    def _direction_image(self, obs: StackedObservation) -> tuple[jax.Array, jax.Array]:
        direction = self.direction(obs.direction.reshape(obs.direction.shape[0], -1).astype(jnp.float32))
        return direction, self.image(obs.image)

    def features(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """(B, 208) = [direction 16, image 64, mission 128], the heads' input."""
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
                 + (table @ kernel[n_dir + n_img :])[obs.mission_id] + bias)
        return mlp(layers, first)

    def __call__(self, obs: StackedObservation, table: jax.Array | None = None):
        out = self._heads(side_by_side(self.actor(), self.critic()), obs, table)
        return distrax.Categorical(logits=out[:, :-1]), out[:, -1]

    def logits(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """The actor alone (B, 7), for distillation (the critic is not computed)."""
        return self._heads(self.actor(), obs, table)

    def value(self, obs: StackedObservation, table: jax.Array | None = None) -> jax.Array:
        """The critic alone (B,), for bootstrapping truncated episodes."""
        return self._heads(self.critic(), obs, table)[:, 0]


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
