"""`jaxgrid.checked`: the step's contract checked under jit and vmap, and the same outputs when it holds."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrid

PARAMS = jaxgrid.params_for_task("goto_goal")
CHECKED_STEP = jax.jit(jaxgrid.checked(jaxgrid.step), static_argnums=3)
PLAIN_STEP = jax.jit(jaxgrid.step, static_argnums=3)


@pytest.fixture(scope="module")
def states():
    keys = jax.random.split(jax.random.key(0), 4)
    return jax.jit(jax.vmap(lambda k: jaxgrid.reset(k, PARAMS)[0]))(keys)


def first(tree):
    return jax.tree.map(lambda x: x[0], tree)


@pytest.mark.slow
def test_a_valid_step_passes_and_equals_the_plain_step(states):
    err, out = CHECKED_STEP(jax.random.key(1), first(states), jnp.int32(2), PARAMS)
    assert err.get() is None
    err.throw()  # nothing to raise
    chex.assert_trees_all_equal(out, PLAIN_STEP(jax.random.key(1), first(states), jnp.int32(2), PARAMS))


@pytest.mark.parametrize("action", [7, -1, 2**31 - 1])
def test_an_out_of_range_action_is_caught_under_jit(states, action):
    err, _ = CHECKED_STEP(jax.random.key(1), first(states), jnp.int32(action), PARAMS)
    assert f"action outside 0-6 (got {action})" in err.get()
    with pytest.raises(Exception, match="action outside 0-6"):
        err.throw()


def test_a_float_action_is_refused_when_traced(states):
    with pytest.raises(TypeError, match="action must be an integer"):
        CHECKED_STEP(jax.random.key(1), first(states), jnp.float32(3.7), PARAMS)


def test_broken_states_are_caught(states):
    state = first(states)
    for broken, message in [(state.replace(agent_dir=jnp.int32(5)), "agent_dir outside 0-3"),
                            (state.replace(agent_pos=jnp.array([11, 3], jnp.int32)), "agent_pos outside the 11x11 grid"),
                            (state.replace(mission_id=jnp.int32(jaxgrid.NUM_MISSIONS)), "mission_id outside")]:  # fmt: skip
        err, _ = CHECKED_STEP(jax.random.key(1), broken, jnp.int32(2), PARAMS)
        assert message in err.get()


def test_under_vmap_one_bad_env_fails_the_batch_and_good_batches_pass(states):
    batched = jax.jit(jax.vmap(jaxgrid.checked(jaxgrid.step), in_axes=(None, 0, 0, None)), static_argnums=3)
    err, out = batched(jax.random.key(1), states, jnp.array([0, 1, 2, 3], jnp.int32), PARAMS)
    assert err.get() is None
    np.testing.assert_array_equal(out[0].step_count, states.step_count + 1)
    err, _ = batched(jax.random.key(1), states, jnp.array([0, 1, 9, 3], jnp.int32), PARAMS)
    assert "action outside 0-6" in err.get()
