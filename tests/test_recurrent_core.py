"""The recurrent core (`NetworkConfig.core`, train/recurrent_core.py): a rollout replayed as one sequence is the
steps it was played as, memory reset where episodes end; a core added to a trained network changes nothing until
trained; PPO's update replays its own rollout exactly; and a checkpoint with a core is a stateful executor."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_nets import TINY_NET

from train.executors import model_policy, stateful
from train.network import ActorCritic, add_core, dummy_obs, init_params
from train.ppo_config import PPOConfig
from train.ppo_update import make_update
from train.recurrent_core import next_memory

CORE_NET = dataclasses.replace(TINY_NET, core=8)


def random_obs(key, shape):
    """Stacked observations of leading shape `shape` with random cells, directions and missions."""
    k1, k2, k3 = jax.random.split(key, 3)
    obs = dummy_obs(int(np.prod(shape)))
    direction = jax.nn.one_hot(jax.random.randint(k2, obs.direction.shape[:2], 0, 4), 4, dtype=jnp.uint8)
    obs = obs.replace(image=jax.random.randint(k1, obs.image.shape, 0, 6).astype(jnp.uint8), direction=direction,
                      mission_id=jax.random.randint(k3, obs.mission_id.shape, 0, 55))
    return jax.tree.map(lambda x: x.reshape(tuple(shape) + x.shape[1:]), obs)


@pytest.fixture(scope="module")
def core_model():
    return init_params(jax.random.key(0), CORE_NET)


def test_a_sequence_is_its_steps_with_the_memory_reset_where_an_episode_ended(core_model):
    model, params = core_model
    t, b = 6, 3
    obs = random_obs(jax.random.key(1), (t, b))
    ended = jnp.zeros((t, b), bool).at[2, 0].set(True).at[4, 2].set(True)
    memory0 = jax.random.normal(jax.random.key(2), (b, CORE_NET.core))
    pi, value = model.apply({"params": params}, obs, memory0, ended, method=ActorCritic.sequence)
    step = jax.jit(lambda o, m: model.apply({"params": params}, o, m, method=ActorCritic.recurrent))
    memory, logits, values = memory0, [], []
    for i in range(t):
        step_pi, step_value, out = step(jax.tree.map(lambda x: x[i], obs), memory)
        logits.append(step_pi.logits)
        values.append(step_value)
        memory = next_memory(out, ended[i])
    np.testing.assert_allclose(pi.logits, jnp.concatenate(logits), atol=1e-5)
    np.testing.assert_allclose(value, jnp.concatenate(values), atol=1e-5)
    # the memory it started with reaches env 0 until its episode ended at step 2, and never after
    other = model.apply({"params": params}, obs, -memory0, ended, method=ActorCritic.sequence)[1].reshape(t, b)
    changed = np.abs(np.asarray(other - value.reshape(t, b))) > 1e-6
    assert changed[:3, 0].all() and not changed[3:, 0].any()
    assert changed[:5, 2].all() and not changed[5:, 2].any()
    assert changed[:, 1].all()


def test_a_core_added_to_a_network_changes_nothing_until_trained(core_model):
    model, _ = core_model
    plain = dataclasses.replace(CORE_NET, core=0)
    plain_model, plain_params = init_params(jax.random.key(3), plain)
    params = add_core(plain_params, CORE_NET, jax.random.key(4))
    obs = random_obs(jax.random.key(5), (5,))
    memory = jax.random.normal(jax.random.key(6), (5, CORE_NET.core))
    pi, value = plain_model.apply({"params": plain_params}, obs)
    core_pi, core_value, memory_out = model.apply({"params": params}, obs, memory, method=ActorCritic.recurrent)
    np.testing.assert_allclose(core_pi.logits, pi.logits, atol=1e-6)
    np.testing.assert_allclose(core_value, value, atol=1e-6)
    assert np.abs(np.asarray(memory_out - memory)).max() > 1e-3  # the core itself runs
    with pytest.raises(ValueError, match="recurrent core"):
        model.apply({"params": params}, obs)
    with pytest.raises(ValueError, match="without one"):
        add_core(params, CORE_NET, jax.random.key(4))


@pytest.mark.slow
def test_ppo_replays_its_rollout_as_it_was_played_and_carries_the_memory_on():
    cfg = PPOConfig(task="goto_goal", room_counts=(1,), num_envs=8, num_steps=16, num_minibatches=2, pool_size=32,
                    pool_refresh=8, network=CORE_NET)  # fmt: skip
    fns = make_update(cfg)
    runner = fns.init_runner(jax.random.key(7))
    assert runner.memory.shape == (8, CORE_NET.core) and not np.asarray(runner.memory).any()
    after, traj, _, _, _ = jax.jit(fns.rollout)(runner)
    ended = traj.terminated | traj.truncated
    assert np.asarray(ended).any()  # episodes of one room end within 16 steps: the resets are exercised
    replay_pi, replay_value = fns.setup.model.apply({"params": runner.params}, traj.obs, traj.memory[0], ended,
                                                    method=ActorCritic.sequence)  # fmt: skip
    np.testing.assert_allclose(replay_pi.log_prob(traj.action.reshape(-1)), traj.log_prob.reshape(-1), atol=1e-5)
    np.testing.assert_allclose(replay_value, traj.value.reshape(-1), atol=1e-5)
    # each step's stored memory is the last one's output, zero after an episode ended
    assert not np.asarray(traj.memory[1:][np.asarray(ended[:-1])]).any()
    assert np.abs(np.asarray(after.memory)).max() > 0
    runner, metrics = jax.jit(fns.update)(after)
    assert np.isfinite(float(metrics["total_loss"])) and int(runner.update) == 1


def test_a_network_with_a_core_is_a_stateful_executor(core_model):
    model, params = core_model
    init, act = stateful(model_policy(CORE_NET))
    obs = random_obs(jax.random.key(8), (4,))

    class States:  # the policy reads only the batch shape of the env states
        step_count = jnp.zeros(4, jnp.int32)

    memory = init(States)
    assert memory.shape == (4, CORE_NET.core) and not np.asarray(memory).any()
    actions, memory = act((params, None), States, obs, None, memory)
    pi, _, out = model.apply({"params": params}, obs, jnp.zeros((4, CORE_NET.core)), method=ActorCritic.recurrent)
    np.testing.assert_array_equal(actions, jnp.argmax(pi.logits, -1))
    np.testing.assert_allclose(memory, out, atol=1e-6)


@pytest.mark.slow
def test_imitation_replays_its_rollout_and_the_teacher_remembers_across_rollouts():
    from train.imitate import ImitateConfig, make_imitation

    cfg = ImitateConfig(task="goto_goal", room_counts=(2,), num_envs=8, num_steps=8, num_minibatches=2, pool_size=32,
                        pool_refresh=8, network=CORE_NET, teacher="explorer-all", oracle_prob=0.0)  # fmt: skip
    fns = make_imitation(cfg)
    runner = fns.init_runner(jax.random.key(9))
    assert runner.teacher_memory.shape == (8, 1, 11, 11) and not np.asarray(runner.teacher_memory).any()
    rollout = jax.jit(fns.rollout)
    after, traj, _, _ = rollout(runner)
    ended = np.asarray(traj.terminated | traj.truncated)
    pi, value = fns.setup.model.apply({"params": runner.params}, traj.obs, traj.core_memory[0], ended,
                                      method=ActorCritic.sequence)  # fmt: skip
    np.testing.assert_allclose(value, traj.value.reshape(-1), atol=1e-5)
    np.testing.assert_array_equal(jnp.argmax(pi.logits, -1), traj.learner_action.reshape(-1))  # greedy learner
    # an env whose episode goes on past the rollout keeps what its teacher saw: the next rollout starts from it
    again, traj2, _, _ = rollout(after)
    running = ~ended.any(0) & ~np.asarray(traj2.terminated | traj2.truncated).any(0)
    first, second = (np.asarray(r.teacher_memory).reshape(8, -1) for r in (after, again))
    assert running.any() and first[running].any(-1).all()
    assert (second[running] >= first[running]).all()  # every cell seen in the first rollout is still remembered
    runner, metrics = jax.jit(fns.update)(after)
    assert np.isfinite(float(metrics["total_loss"]))
