"""Observation and action spaces in gymnax's style: `sample(key)` and `contains(x)` are pure JAX.

Small on purpose: `Discrete` for the action, the direction and the mission id, `Box` for the image and the
mission tokens, `Dict` for the observation pytree. They describe one env (no batch axis) and work inside
`jit` and `vmap`; the Gymnasium adapter (`jaxgrid.gymnasium_env`) turns them into `gymnasium.spaces`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Discrete:
    """The integers 0 .. n - 1, a () scalar of `dtype`."""

    n: int
    dtype: np.dtype = np.dtype(np.int32)

    def __post_init__(self):
        if not isinstance(self.n, int) or self.n <= 0:
            raise ValueError(f"Discrete needs a positive integer n, got {self.n!r}")
        object.__setattr__(self, "dtype", np.dtype(self.dtype))

    @property
    def shape(self) -> tuple[int, ...]:
        return ()

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.n, dtype=self.dtype)

    def contains(self, x) -> jax.Array:
        """() bool: `x` is an integer scalar in range (a float, a bool or a batch is not)."""
        x = jnp.asarray(x)
        if x.shape != () or not jnp.issubdtype(x.dtype, jnp.integer):
            return jnp.bool_(False)
        return (x >= 0) & (x < self.n)


@dataclasses.dataclass(frozen=True)
class Box:
    """Arrays of `shape` and `dtype` with every element in [low, high] (scalar bounds)."""

    low: float
    high: float
    shape: tuple[int, ...]
    dtype: np.dtype = np.dtype(np.float32)

    def __post_init__(self):
        if not self.low <= self.high:
            raise ValueError(f"Box needs low <= high, got low={self.low!r}, high={self.high!r}")
        object.__setattr__(self, "shape", tuple(int(d) for d in self.shape))
        object.__setattr__(self, "dtype", np.dtype(self.dtype))

    def sample(self, key: jax.Array) -> jax.Array:
        if jnp.issubdtype(self.dtype, jnp.integer):
            return jax.random.randint(key, self.shape, self.low, self.high + 1, dtype=self.dtype)
        return jax.random.uniform(key, self.shape, self.dtype, self.low, self.high)

    def contains(self, x) -> jax.Array:
        """() bool: `x` has this shape, a dtype of the same kind (integer or float) and lies inside the bounds."""
        x = jnp.asarray(x)
        if x.shape != self.shape or jnp.issubdtype(x.dtype, jnp.integer) != jnp.issubdtype(self.dtype, jnp.integer):
            return jnp.bool_(False)
        return jnp.all((x >= self.low) & (x <= self.high))


@dataclasses.dataclass(frozen=True)
class Dict:
    """A named collection of spaces; `sample` returns a dict, `contains` reads a mapping or an object's
    attributes (e.g. a `jaxgrid.Observation`) by the same names."""

    spaces: Mapping[str, Discrete | Box | Dict]

    def __hash__(self):
        return hash(tuple(self.spaces.items()))

    def sample(self, key: jax.Array) -> dict:
        keys = jax.random.split(key, len(self.spaces))
        return {name: space.sample(k) for (name, space), k in zip(self.spaces.items(), keys)}

    def contains(self, x) -> jax.Array:
        ok = jnp.bool_(True)
        for name, space in self.spaces.items():
            value = x.get(name) if isinstance(x, Mapping) else getattr(x, name, None)
            if value is None:
                return jnp.bool_(False)
            ok = ok & space.contains(value)
        return ok
