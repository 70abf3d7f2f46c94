"""train/imitate.py: the oracle labels every step, the mixture follows its schedule, the loss
is cross-entropy to the labels, and a short run makes the learner agree with the oracle far
more than at initialisation; the run folder is PPO's (checkpoint loads for fine-tuning)."""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_nets import FAST_NET

from jaxgrid.observation import target_in_frames
from train import checkpoint as ckpt
from train import imitate
from train.executors import load_model
from train.oracle import optimal_actions, oracle_action

TINY = imitate.ImitateConfig(task="goto_goal", room_counts=(1,), total_steps=24 * 64 * 8, num_envs=64, num_steps=8,
                             num_epochs=16, num_minibatches=2, pool_size=64, pool_refresh=32, oracle_prob=0.5,
                             oracle_decay=0.5, lr_init=3e-3, lr_final=1e-3, network=FAST_NET)  # fmt: skip


def test_config_checks_and_schedule():
    with pytest.raises(ValueError, match="oracle_prob"):
        TINY.replace(oracle_prob=1.0)
    with pytest.raises(ValueError, match="oracle_decay"):
        TINY.replace(oracle_decay=0.0)
    with pytest.raises(ValueError, match="teacher"):
        TINY.replace(teacher="human")
    with pytest.raises(ValueError, match="label_where"):
        TINY.replace(label_where="somewhere")
    assert TINY.num_updates == 24
    assert float(TINY.oracle_prob_at(0)) == 0.5
    assert float(TINY.oracle_prob_at(6)) == pytest.approx(0.25)
    assert float(TINY.oracle_prob_at(12)) == 0.0 and float(TINY.oracle_prob_at(20)) == 0.0
    assert imitate.ImitateConfig.from_dict(TINY.to_dict()) == TINY


@pytest.fixture(scope="module")
def rollout():
    """One labelled rollout of TINY from fresh envs: (runner before it, traj, returns, stats); compiled once for
    the tests below (the loss's settings leave the rollout alone)."""
    fns = imitate.make_imitation(TINY)
    runner = fns.init_runner(jax.random.key(0))
    _, traj, returns, stats = jax.jit(fns.rollout)(runner)
    return runner, traj, returns, stats


@pytest.mark.slow
def test_every_step_is_labelled_with_the_oracles_action(rollout):
    runner, traj, returns, stats = rollout
    assert traj.label.shape == (TINY.num_steps, TINY.num_envs) and returns.shape == traj.label.shape
    # the first step's observations are the runner's envs: their labels are the oracle's on those states
    np.testing.assert_array_equal(traj.label[0], jax.vmap(oracle_action)(runner.env.env))
    assert float(stats["oracle_prob"]) == 0.5
    np.testing.assert_array_equal(traj.allowed, jax.nn.one_hot(traj.label, 7, dtype=bool))  # target "oracle"
    assert traj.imitated.all()  # label_where "all"
    fns = imitate.make_imitation(TINY.replace(target="shortest", label_where="target-seen"))
    _, traj, _, stats = jax.jit(fns.rollout)(runner)
    np.testing.assert_array_equal(traj.allowed[0], jax.vmap(optimal_actions)(runner.env.env))
    assert traj.allowed[jnp.arange(TINY.num_steps)[:, None], jnp.arange(TINY.num_envs)[None], traj.label].all()
    # imitated where the stack shows the goal, on the observation the label is for
    seen = np.asarray(target_in_frames(traj.obs.image, traj.obs.mission_id).any(-1))
    np.testing.assert_array_equal(traj.imitated, seen)
    assert 0 < seen.mean() < 1 and float(stats["imitated"]) == pytest.approx(seen.mean())


@pytest.mark.slow  # a second rollout compile
def test_the_explorer_teacher_labels_on_what_the_learner_has_seen(rollout):
    from train import explorer as ex

    runner = rollout[0]
    fns = imitate.make_imitation(TINY.replace(teacher="explorer", target="shortest"))
    _, traj, _, _ = jax.jit(fns.rollout)(runner)
    # the first step's memory is the first view alone
    memory = jax.vmap(lambda st: ex.remember(ex.initial_memory(ex.FRAME_STACK_WINDOW), st, ex.FRAME_STACK_WINDOW))(runner.env.env)
    label, allowed = jax.vmap(ex.explorer_decision)(runner.env.env, memory)
    np.testing.assert_array_equal(traj.label[0], label)
    np.testing.assert_array_equal(traj.allowed[0], allowed)
    assert np.any(np.asarray(traj.label[0]) != np.asarray(jax.vmap(oracle_action)(runner.env.env)))


@pytest.mark.slow
def test_loss_is_cross_entropy_to_the_labels(rollout):
    runner, traj, returns, _ = rollout
    fns = imitate.make_imitation(TINY.replace(label_smoothing=0.0, vf_coef=0.0))  # the loss's setup, not compiled
    obs = jax.tree.map(lambda x: x[0], traj.obs)
    every = jnp.ones(TINY.num_envs, bool)
    total, aux = imitate._loss(fns.setup, runner.params, (obs, traj.label[0], traj.allowed[0], every, returns[0]))
    pi, _ = fns.setup.model.apply({"params": runner.params}, obs, fns.setup.mission_table(runner.params))
    ce = -jnp.take_along_axis(jax.nn.log_softmax(pi.logits), traj.label[0][:, None], axis=1)[:, 0]
    np.testing.assert_allclose(total, ce.mean(), rtol=1e-5)
    assert 0.0 <= float(aux["agreement"]) <= 1.0
    # with a mask (label_where): the mean over the imitated states; the others' labels do not matter
    half = jnp.arange(TINY.num_envs) % 2 == 0
    total, _ = imitate._loss(fns.setup, runner.params, (obs, traj.label[0], traj.allowed[0], half, returns[0]))
    np.testing.assert_allclose(total, ce[::2].mean(), rtol=1e-5)
    other = jnp.where(half, traj.label[0], (traj.label[0] + 1) % 7)
    again, _ = imitate._loss(fns.setup, runner.params, (obs, other, traj.allowed[0], half, returns[0]))
    np.testing.assert_allclose(again, total, rtol=1e-6)


@pytest.mark.slow
def test_shortest_target_is_minus_log_of_the_sets_probability():
    logits = jnp.array([[2.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.5], [0.0] * 7])
    allowed = jnp.array([[True, False, True, False, False, False, False], [False] * 6 + [True]])
    label = jnp.array([2, 6])
    p = jax.nn.softmax(logits)
    np.testing.assert_allclose(imitate.imitation_loss(logits, label, allowed, "shortest", 0.0),
                               -jnp.log(jnp.array([p[0, 0] + p[0, 2], p[1, 6]])), rtol=1e-6)  # fmt: skip
    # a one-action set is the unsmoothed cross-entropy; the oracle target ignores the set
    single = jax.nn.one_hot(label, 7, dtype=bool)
    np.testing.assert_allclose(imitate.imitation_loss(logits, label, single, "shortest", 0.0),
                               imitate.imitation_loss(logits, label, allowed, "oracle", 0.0), rtol=1e-6)  # fmt: skip
    with pytest.raises(ValueError, match="target"):
        TINY.replace(target="best")


@pytest.mark.slow
def test_a_short_run_learns_to_agree_with_the_oracle(tmp_path):
    metrics = imitate.train(TINY, tmp_path / "run", log=lambda _: None)
    with open(tmp_path / "run" / "curve.csv") as f:
        first = next(csv.DictReader(f))
    # the learner's own choices on its own states, against the oracle's: at init vs after 24 updates
    assert float(first["learner_agreement"]) < 0.3 and metrics["learner_agreement"] > 0.5, (first, metrics)
    assert metrics["oracle_prob"] == 0.0
    model, params, restored = load_model(tmp_path / "run")
    assert ckpt.trained_task(restored.config) == "goto_goal"
    assert imitate.ImitateConfig.from_dict(restored.config["imitate"]) == TINY
    assert (tmp_path / "run" / "curve.png").stat().st_size > 1000
