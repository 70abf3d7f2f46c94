"""The image encoder's 2x2 convolutions (SPEC B3): banded row matmuls, and the first layer fused.

`Conv2x2` is a 2x2, stride-1, VALID convolution with `nn.Conv`'s parameters, computed as one
matmul per pair of input rows. The first layer reads the uint8 frame stack as it is
(`frame_stack_conv2x2`) and fuses its max-pool and relu (`frame_stack_conv_pool`); both have
hand-written backwards that compute the kernel gradient only (the observation has none).
Measurements behind these choices: docs/PERFORMANCE.md, "Network kernels".
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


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
    entries are mostly zero (2.3x fewer multiplies). The backward computes the kernel gradient
    only (the image has none), as pairs^T @ dy. On XLA:CPU this layer is bound by memory
    traffic (docs/PERFORMANCE.md, "Network kernels")."""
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
    gradient inside a `scan` (the minibatch loop) is far slower; and why not im2col: the row
    form reads contiguous (W * C)-wide slices instead of C-wide ones, faster for the whole
    encoder despite its extra zero multiplies (docs/PERFORMANCE.md, "Network kernels (from
    train/network.py)"; the 7-wide first layer, where they were most, runs in blocks of
    columns: `frame_stack_conv2x2`). Input: (B, H, W, C)
    floats, or the integer frame stack (B, F, H, W, C') whose channels are the F x C' (oldest
    frame first), read as its values x `input_scale` (the observation, through
    `frame_stack_conv2x2`); `input_scale` is one number or one per input channel (then it
    multiplies the kernel). With `pool`, the output is relu(max_pool_2x2(conv + bias)), the
    first layer's (`frame_stack_conv_pool` for the frame stack).
    """

    features: int
    input_scale: float | tuple[float, ...] = 1.0
    pool: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        frames = x.ndim == 5
        b, h, w, c = (x.shape[0], *x.shape[2:4], x.shape[1] * x.shape[4]) if frames else x.shape
        kernel = self.param("kernel", nn.initializers.orthogonal(math.sqrt(2)), (2, 2, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        scale = self.input_scale
        if isinstance(scale, tuple):  # one scale per input channel: applied to the kernel, whose gradient follows
            if len(scale) != c:
                raise ValueError(f"input_scale has {len(scale)} channel scales for {c} input channels")
            kernel, scale = kernel * jnp.asarray(scale, kernel.dtype)[:, None], 1.0
        if frames:
            if not jnp.issubdtype(x.dtype, jnp.integer):
                raise TypeError(f"a frame-stack input must be integer (the observation), got {x.dtype}")
            if self.pool:
                return frame_stack_conv_pool(x, kernel, bias, scale)
            return frame_stack_conv2x2(x, kernel, scale) + bias
        out = (_row_pairs(x * scale) @ _band(kernel, w)).reshape(b, h - 1, w - 1, self.features) + bias
        return nn.relu(max_pool_2x2(out)) if self.pool else out


def max_pool_2x2(x: jax.Array) -> jax.Array:
    """2x2 max pooling, stride 2 (floor), as the max of four strided views (a cheap gradient)."""
    h, w = x.shape[1] // 2 * 2, x.shape[2] // 2 * 2
    return jnp.maximum(
        jnp.maximum(x[:, 0:h:2, 0:w:2], x[:, 0:h:2, 1:w:2]), jnp.maximum(x[:, 1:h:2, 0:w:2], x[:, 1:h:2, 1:w:2])
    )
