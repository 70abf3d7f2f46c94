"""The gymnax-style env (jaxgrid.make, jaxgrid/functional_env.py, jaxgrid/spaces.py): ids, spaces, checked
actions, and a PureJaxRL-style jitted rollout that equals today's jaxgrid.reset / jaxgrid.step step for step."""

import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrid
from jaxgrid import spaces
from jaxgrid.constants import NUM_ACTIONS
from jaxgrid.registry import TASK_NAMES, params_for_id

# One world for the rollouts (every kind of subtask, 2-4 rooms), with a short budget so episodes also truncate.
ROLLOUT_ID, ROLLOUT_MAX_STEPS = "JaxGrid-All-v0", 12
N_ENVS, N_STEPS = 4, 40
# today's API, jitted once for the module
REF_RESET = jax.jit(jaxgrid.reset, static_argnums=1)
REF_STEP = jax.jit(jaxgrid.step, static_argnums=3)


def test_every_task_and_room_count_has_an_id():
    ids = jaxgrid.registered_environments()
    assert len(ids) == len(set(ids)) == len(jaxgrid.TASKS) * 5
    for task, name in TASK_NAMES.items():
        assert params_for_id(f"JaxGrid-{name}-v0") == jaxgrid.params_for_task(task)
        for rooms in (1, 2, 3, 4):
            params = params_for_id(f"JaxGrid-{name}-R{rooms}-v0")
            assert params == jaxgrid.params_for_task(task, room_counts=(rooms,))
    assert all(re.fullmatch(r"JaxGrid-[A-Za-z]+(-R[1-4])?-v0", i) for i in ids)
    env, params = jaxgrid.make("JaxGrid-Complex-v0", see_through_walls=False)
    assert params == jaxgrid.params_for_task("complex", see_through_walls=False) == env.default_params
    assert env.name == "JaxGrid-Complex-v0" and env.num_actions == NUM_ACTIONS


def test_a_bad_id_names_the_close_ones():
    with pytest.raises(ValueError, match="did you mean JaxGrid-GoToGoal-R1-v0"):
        jaxgrid.make("JaxGrid-GotoGoal-R1-v0")
    with pytest.raises(ValueError, match=r"unknown jaxgrid env id 'CartPole-v1'.*registered_environments"):
        jaxgrid.make("CartPole-v1")
    with pytest.raises(ValueError, match="has 2 room"):
        jaxgrid.make("JaxGrid-Toggle-R2-v0", room_counts=(3,))
    with pytest.raises(ValueError, match="max_steps"):  # overrides are validated by EnvParams
        jaxgrid.make("JaxGrid-Toggle-v0", max_steps=0)


@pytest.mark.slow
def test_spaces_sample_inside_and_check_in_jit():
    env, params = jaxgrid.make("JaxGrid-Pickup-R1-v0")
    action_space, obs_space = env.action_space(params), env.observation_space(params)
    keys = jax.random.split(jax.random.key(0), 256)
    actions = jax.jit(jax.vmap(action_space.sample))(keys)
    assert actions.dtype == jnp.int32 and set(np.asarray(actions).tolist()) == set(range(NUM_ACTIONS))
    assert bool(jax.vmap(action_space.contains)(actions).all())
    for bad in (-1, NUM_ACTIONS, 2.0, jnp.array([1, 2])):
        assert not bool(action_space.contains(bad)), bad
    sample = jax.jit(obs_space.sample)(jax.random.key(1))
    assert sample["image"].shape == (7, 7, 3) and sample["image"].dtype == jnp.uint8
    assert sample["mission"].shape == (32,) and int(sample["mission"].max()) <= 31
    assert bool(jax.jit(obs_space.contains)(sample))
    image = spaces.Box(0, 255, (7, 7, 3), np.uint8)
    assert not bool(image.contains(np.zeros((7, 7), np.uint8))) and not bool(image.contains(np.zeros((7, 7, 3))))
    with pytest.raises(ValueError):
        spaces.Discrete(0)


@pytest.fixture(scope="module")
def rollout():
    """A PureJaxRL-style rollout: one jit, envs reset under vmap, a lax.scan of vmapped env.step with actions
    drawn from the action space; returns the keys, actions and everything each step returned."""
    env, params = jaxgrid.make(ROLLOUT_ID, max_steps=ROLLOUT_MAX_STEPS)

    @jax.jit
    def run(key):
        key_reset, key_steps = jax.random.split(key)
        reset_keys = jax.random.split(key_reset, N_ENVS)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(reset_keys, params)

        def one_step(carry, key):
            obs, state = carry
            key_act, key_step = jax.random.split(key)
            actions = jax.vmap(env.action_space(params).sample)(jax.random.split(key_act, N_ENVS))
            step_keys = jax.random.split(key_step, N_ENVS)
            obs, state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                step_keys, state, actions, params)
            return (obs, state), (step_keys, actions, obs, state, reward, done, info)

        _, trajectory = jax.lax.scan(one_step, (obs, state), jax.random.split(key_steps, N_STEPS))
        return reset_keys, obs, state, trajectory

    reset_keys, obs, state, (step_keys, *steps) = run(jax.random.key(7))
    obs, state, steps = jax.device_get((obs, state, steps))  # NumPy: the replay below slices it thousands of times
    return env, params, (reset_keys, obs, state, (step_keys, *steps))


def _tree_equal(a, b, where: str):
    flat_a, tree_a = jax.tree.flatten(a)
    flat_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b, where
    for x, y in zip(flat_a, flat_b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=where)


def _row(tree, *index):
    return jax.tree.map(lambda x: x[index], tree)


@pytest.mark.slow
def test_rollout_shapes_and_spaces(rollout):
    env, params, (_, first_obs, _, (_, _, obs, state, reward, done, info)) = rollout
    assert obs.image.shape == (N_STEPS, N_ENVS, 7, 7, 3) and obs.image.dtype == jnp.uint8
    assert reward.shape == done.shape == (N_STEPS, N_ENVS) and reward.dtype == jnp.float32 and done.dtype == jnp.bool_
    assert set(info) >= {"terminated", "truncated", "discount", "final_obs", "subtask_success", "reached_goal"}
    contains = jax.vmap(jax.vmap(env.observation_space(params).contains))
    assert bool(contains(obs).all()) and bool(contains(info["final_obs"]).all())
    assert bool(jax.vmap(env.observation_space(params).contains)(first_obs).all())
    # random actions end episodes both ways: a `done` action (terminated) and the short step budget (truncated)
    assert bool((info["terminated"] & ~info["truncated"]).any()) and bool((info["truncated"] & ~info["terminated"]).any())
    np.testing.assert_array_equal(done, info["terminated"] | info["truncated"])
    np.testing.assert_array_equal(info["discount"], np.where(info["terminated"], 0.0, 1.0))
    assert int(state.step_count.max()) < ROLLOUT_MAX_STEPS  # auto-reset: no env runs past its budget


@pytest.mark.slow
def test_rollout_equals_todays_api_step_for_step(rollout):
    """Replay every env with jaxgrid.reset / jaxgrid.step: same keys and actions, same obs, states, rewards;
    where an episode ends, the next one is jaxgrid.reset with that step's key."""
    _, params, (reset_keys, first_obs, first_state, trajectory) = rollout
    step_keys, actions, obs, states, rewards, done, info = trajectory
    ends = 0
    for i in range(N_ENVS):
        state, ob = REF_RESET(reset_keys[i], params)
        _tree_equal((ob, state), (_row(first_obs, i), _row(first_state, i)), f"reset of env {i}")
        for t in range(N_STEPS):
            state, ob, reward, terminated, truncated, _ = REF_STEP(None, state, actions[t, i], params)
            where = f"env {i}, step {t}"
            assert float(reward) == float(rewards[t, i]) and bool(terminated | truncated) == bool(done[t, i]), where
            assert bool(terminated) == bool(info["terminated"][t, i]), where
            _tree_equal(ob, _row(info["final_obs"], t, i), where + " (final obs)")
            if terminated | truncated:
                ends += 1
                state, ob = REF_RESET(step_keys[t, i], params)
            _tree_equal((ob, state), (_row(obs, t, i), _row(states, t, i)), where)
    assert ends >= N_ENVS  # the comparison crossed several episode boundaries


@pytest.mark.slow
def test_one_env_and_nested_vmaps_equal_the_batched_rollout(rollout):
    """The auto-reset's three paths agree: one env (lax.cond), a vmap over a vmap (the batching rule under a
    second batching), and a state shared by every key (the rule broadcasting its unbatched inputs)."""
    env, params, (_, _, first_state, trajectory) = rollout
    step_keys, actions, obs, states, *_ = trajectory

    @jax.jit
    def replay(state, step_keys, actions):
        def one(state, xs):
            obs, state, *_ = env.step(xs[0], state, xs[1], params)
            return state, (obs, state)
        return jax.lax.scan(one, state, (step_keys, actions))[1]

    single = replay(_row(first_state, 0), step_keys[:, 0], actions[:, 0])
    _tree_equal(single, (_row(obs, slice(None), 0), _row(states, slice(None), 0)), "one env")
    half = N_ENVS // 2
    split = lambda x: x.reshape((2, half) + x.shape[1:])  # noqa: E731
    nested = jax.jit(jax.vmap(jax.vmap(replay)))(
        jax.tree.map(split, first_state),
        jnp.moveaxis(step_keys, 1, 0).reshape(2, half, N_STEPS),
        jnp.moveaxis(actions, 1, 0).reshape(2, half, N_STEPS),
    )
    _tree_equal(nested, jax.tree.map(lambda x: split(jnp.moveaxis(x, 1, 0)), (obs, states)), "vmap of vmap")
    t = int(np.argmax(np.asarray(trajectory[5]).any(axis=1)))  # a step where some env ended
    shared = jax.jit(jax.vmap(env.step, in_axes=(0, None, None, None)))(step_keys[t], _row(states, t, 0), 6, params)
    ended = np.asarray(shared[3])
    assert ended.all()  # `done` (action 6) ends every copy, so each starts the layout of its own key
    for i in range(N_ENVS):
        ref_state, ref_obs = REF_RESET(step_keys[t, i], params)
        _tree_equal((_row(shared[0], i), _row(shared[1], i)), (ref_obs, ref_state), f"shared state, key {i}")


@pytest.mark.slow
def test_checked_actions_outside_jit():
    env, params = jaxgrid.make(ROLLOUT_ID, max_steps=ROLLOUT_MAX_STEPS)
    state, _ = REF_RESET(jax.random.key(0), params)
    for bad, error, message in ((7, ValueError, "out of range"), (-1, ValueError, "out of range"),
                                (np.array([1, 2]), ValueError, "scalar"), (2.0, TypeError, "dtype float"),
                                (True, TypeError, "bool"), (jnp.float32(1), TypeError, "dtype float")):
        with pytest.raises(error, match=message):
            env.step_env(None, state, bad, params)
    with pytest.raises(ValueError, match="out of range"):  # the auto-resetting step checks the same way
        env.step(jax.random.key(0), state, 9, params)
    for good in (2, np.int64(2), jnp.int32(2), np.array(2, np.uint8)):
        _, next_state, *_ = env.step_env(None, state, good, params)
        assert int(next_state.step_count) == 1
    # traced actions are not checked (nothing to check), and the check adds nothing to a jitted program
    stepped = jax.jit(lambda a: env.step_env(None, state, a, params)[1].step_count)(jnp.int32(2))
    assert int(stepped) == 1
    with pytest.raises(TypeError, match="EnvParams"):
        env.step_env(None, state, 2, {"max_steps": 3})


@pytest.mark.slow
def test_jaxgrid_imports_no_gymnasium():
    """gymnasium is an optional extra: only jaxgrid.gymnasium_env imports it."""
    code = "import sys, jaxgrid, jaxgrid.functional_env, jaxgrid.registry; assert 'gymnasium' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))
