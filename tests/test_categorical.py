"""train/categorical.py: the policy's distribution against NumPy float64 arithmetic, its draws against its probabilities."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from train.categorical import Categorical


def _softmax64(x):
    x = np.asarray(x, np.float64)
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def test_values_are_those_of_the_softmax():
    raw = 3 * jax.random.normal(jax.random.key(0), (64, 7))
    pi = Categorical.from_logits(raw)
    p = _softmax64(raw)
    np.testing.assert_allclose(pi.probs, p, atol=1e-6)
    np.testing.assert_allclose(pi.logits, np.log(p), atol=1e-5)  # stored normalised, whatever the raw offset
    np.testing.assert_allclose(Categorical.from_logits(raw + 5.0).logits, pi.logits, atol=1e-5)
    action = np.arange(64) % 7
    np.testing.assert_allclose(pi.log_prob(jnp.asarray(action)), np.log(p[np.arange(64), action]), atol=1e-5)
    np.testing.assert_allclose(pi.entropy(), -(p * np.log(p)).sum(-1), atol=1e-5)
    np.testing.assert_array_equal(pi.mode(), p.argmax(-1))
    # a one-hot policy: zero entropy, no NaN from 0 * log 0
    sure = Categorical.from_logits(jnp.where(jnp.arange(7) == 2, 0.0, -jnp.inf)[None])
    assert float(sure.entropy()[0]) == 0.0 and float(sure.log_prob(jnp.array([2]))[0]) == 0.0


def test_draws_follow_the_probabilities_and_a_jitted_function_returns_it():
    raw = jnp.array([[2.0, 1.0, 0.0, -1.0, -2.0, 0.5, 1.5]])
    pi = jax.jit(Categorical.from_logits)(jnp.repeat(raw, 20000, axis=0))  # a pytree through jit
    draws = pi.sample(seed=jax.random.key(3))
    chex.assert_shape(draws, (20000,))
    chex.assert_type(draws, jnp.int32)
    freq = np.bincount(np.asarray(draws), minlength=7) / draws.size
    np.testing.assert_allclose(freq, _softmax64(raw)[0], atol=0.012)  # about 4 standard errors at 20k draws
    grad = jax.grad(lambda r: Categorical.from_logits(r).log_prob(jnp.array([1])).sum())(raw)
    np.testing.assert_allclose(grad, np.eye(7)[1][None] - _softmax64(raw), atol=1e-6)
