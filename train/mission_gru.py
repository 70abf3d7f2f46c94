"""The mission GRU (SPEC B3): PyTorch's GRU over the mission strings, run over their prefix forest.

Missions that start alike ("go to the ", "pick up ") share their GRU states up to where they
differ, so the recurrence runs over the tree of distinct prefixes (`prefix_tree`: 1,177 states
for the 55 x 32 tokens of `jaxgrid.MISSION_TOKENS`, a third fewer) with exactly the
per-mission result. `PrefixForest` pads the trees of G groups of missions to common level
sizes, so that one batched recurrence runs them and each device of a mesh can run its own
group. The recurrence has a hand-written backward (`forest_gru_recurrence`). Why a table of
missions at all: docs/DESIGN.md, "The mission table".
"""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def symmetric_uniform(bound: float):
    """U(-bound, bound), PyTorch's default GRU initialisation for bound = 1/sqrt(hidden)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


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


def prefix_forest(tokens: np.ndarray, groups: int = 1, shared: bool = True) -> PrefixForest:
    """The `PrefixForest` of integer token sequences (M, L) (a static NumPy array) split into
    `groups` groups (contiguous in sorted order); `groups=1` is the `prefix_tree` of them all.
    `shared=False` gives the forest in which no two sequences share a prefix (each its own chain),
    whose levels after the first are all identities: one scanned step (see `MIN_SCANNED_RUN`)."""
    tokens = np.ascontiguousarray(tokens, np.int64)
    if tokens.ndim != 2:
        raise ValueError(f"prefix_forest expects (sequences, length) tokens, got shape {tokens.shape}")
    if not shared:
        tokens = _chain_tokens(*tokens.shape)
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


# Runs of at least this many consecutive levels whose parents are the identity (every sequence already its own
# node: the mission table's last 15 levels, where only padding is left) run as one `lax.scan` instead of unrolled.
# Their steps have one shape, so one compiled body serves them all; unrolled, they were half the levels every
# trainer program compiles (docs/PERFORMANCE.md, "Network kernels").
MIN_SCANNED_RUN = 4


@dataclasses.dataclass(frozen=True)
class _Segment:
    """Levels `start .. stop - 1` of a forest: one unrolled level, or a scanned run of identity levels of one size."""

    start: int
    stop: int
    scanned: bool


def _segments(forest: PrefixForest, min_scanned_run: int) -> tuple[_Segment, ...]:
    segments, t, levels = [], 0, len(forest.parents)
    while t < levels:
        stop = t
        while t > 0 and stop < levels and forest.parents[stop] is None:
            stop += 1
        if stop - t >= min_scanned_run:
            segments.append(_Segment(t, stop, True))
            t = stop
        else:
            segments.append(_Segment(t, t + 1, False))
            t += 1
    return tuple(segments)


def _by_level(a, seg: _Segment, offsets):
    """(G, N, C) node array -> (T, G, n, C) of a scanned segment's T levels of n nodes each."""
    g, t = a.shape[0], seg.stop - seg.start
    part = a[:, offsets[seg.start] : offsets[seg.stop]]
    return part.reshape(g, t, -1, a.shape[-1]).swapaxes(0, 1)


def _by_node(a):
    """(T, G, n, C) -> (G, T n, C): `_by_level`'s inverse."""
    t, g, n, c = a.shape
    return a.swapaxes(0, 1).reshape(g, t * n, c)


def _level_forward(x, hp, w_h, b_h):
    """One GRU step on a level: inputs x (G, n, 3H) and parent states hp (G, n, H) -> (states, residuals)."""
    h_dim = w_h.shape[0]
    hh = _rows_matmul(hp, w_h) + b_h
    r = jax.nn.sigmoid(x[..., :h_dim] + hh[..., :h_dim])
    z = jax.nn.sigmoid(x[..., h_dim : 2 * h_dim] + hh[..., h_dim : 2 * h_dim])
    hn = hh[..., 2 * h_dim :]
    n = jnp.tanh(x[..., 2 * h_dim :] + r * hn)
    return (1.0 - z) * n + z * hp, (hp, r, z, n, hn)


def _level_backward(dh, residuals, w_h):
    """dh (G, n, H) on a level's states -> (d_hh, d_projected, d_parent_states) of that level."""
    hp, r, z, n, hn = residuals
    da_n = dh * (1.0 - z) * (1.0 - n * n)
    da_z = dh * (hp - n) * z * (1.0 - z)
    da_r = da_n * hn * r * (1.0 - r)
    d_hh = jnp.concatenate([da_r, da_z, da_n * r], axis=-1)
    d_proj = jnp.concatenate([da_r, da_z, da_n], axis=-1)
    return d_hh, d_proj, dh * z + _rows_matmul(d_hh, w_h.T)


def _forest_gru_forward(forest: PrefixForest, w_h, b_h, projected, min_scanned_run: int = MIN_SCANNED_RUN):
    """PyTorch's GRU over the forest: projected (G, N, 3H) = x W_i + b_i per node ->
    (final states per slot (G, S, H), residuals)."""
    h = None  # the root's state is zero
    saved = []
    for seg in _segments(forest, min_scanned_run):
        if seg.scanned:
            h, res = jax.lax.scan(lambda h, x: _level_forward(x, h, w_h, b_h), h, _by_level(projected, seg, forest.offsets))
            saved.append(tuple(_by_node(a) for a in res))
            continue
        x = projected[:, forest.offsets[seg.start] : forest.offsets[seg.stop]]
        hp = jnp.zeros(x.shape[:2] + w_h.shape[:1], x.dtype) if h is None else _parent_states(h, forest.parents[seg.start])
        h, res = _level_forward(x, hp, w_h, b_h)
        saved.append(res)
    residuals = tuple(jnp.concatenate(parts, axis=1) for parts in zip(*saved))  # each (G, N, .)
    return _parent_states(h, forest.leaf), residuals


@functools.lru_cache(maxsize=None)
def forest_gru_recurrence(forest: PrefixForest, min_scanned_run: int = MIN_SCANNED_RUN):
    """f(w_h, b_h, projected (G, N, 3H)) -> final states per slot (G, S, H), with a hand-written backward.

    The backward (cuDNN style) walks the levels in reverse, only propagating dh (summed into
    each parent over its children, as a matmul with `child_sum`, not a scatter) and keeping
    the gate gradients; the weight gradient is then one (H, G N) @ (G N, 3H) matmul instead of
    one small accumulation per level. The python loops unroll, so the small per-level steps fuse
    (faster than a scan on XLA:CPU: docs/PERFORMANCE.md, "Network kernels"), except runs of
    identity levels (`MIN_SCANNED_RUN`), which scan."""
    segments = _segments(forest, min_scanned_run)

    @jax.custom_vjp
    def f(w_h, b_h, projected):
        return _forest_gru_forward(forest, w_h, b_h, projected, min_scanned_run)[0]

    def fwd(w_h, b_h, projected):
        out, residuals = _forest_gru_forward(forest, w_h, b_h, projected, min_scanned_run)
        return out, (w_h, residuals)

    def bwd(saved, d_out):
        w_h, residuals = saved
        dh = jnp.einsum("gns,gsh->gnh", forest.leaf_sum, d_out)
        d_hh_parts, d_proj_parts = [], []
        for seg in reversed(segments):
            if seg.scanned:  # identity parents: each level's d_parent is the level below's dh
                def step(dh, res):
                    d_hh, d_proj, d_hp = _level_backward(dh, res, w_h)
                    return d_hp, (d_hh, d_proj)

                by_level = tuple(_by_level(a, seg, forest.offsets) for a in residuals)
                dh, (d_hh, d_proj) = jax.lax.scan(step, dh, by_level, reverse=True)
                d_hh_parts.append(_by_node(d_hh))
                d_proj_parts.append(_by_node(d_proj))
                continue
            t = seg.start
            sl = slice(forest.offsets[t], forest.offsets[t + 1])
            d_hh, d_proj, d_hp = _level_backward(dh, tuple(a[:, sl] for a in residuals), w_h)
            d_hh_parts.append(d_hh)
            d_proj_parts.append(d_proj)
            if t > 0:
                dh = d_hp if forest.child_sum[t] is None else jnp.einsum("gpc,gch->gph", forest.child_sum[t], d_hp)
        d_hh_all = jnp.concatenate(d_hh_parts[::-1], axis=1)
        hp_all = residuals[0]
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
