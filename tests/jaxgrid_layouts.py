"""Generated layouts for tests, made CHUNK at a time by one jitted function, so every test file that asks for
layouts of the same params reuses one compile of the generator (the costliest compile in the env tests)."""

from __future__ import annotations

import jax
import numpy as np

import jaxgrid

CHUNK = 48
_generate = jax.jit(jax.vmap(jaxgrid.generate, in_axes=(0, None)), static_argnums=1)


def generated(params: jaxgrid.EnvParams, seed: int, n: int = CHUNK):
    """n layouts of `params` from `seed`, as one numpy tree with a leading axis of n."""
    keys = jax.random.split(jax.random.key(seed), -(-n // CHUNK) * CHUNK).reshape(-1, CHUNK)
    parts = [jax.tree.map(np.asarray, _generate(k, params)) for k in keys]
    return jax.tree.map(lambda *x: np.concatenate(x)[:n], *parts)


def take(tree, *index):
    """One layout (or any index) of a batched tree."""
    return jax.tree.map(lambda x: x[index], tree)
