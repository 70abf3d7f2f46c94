"""Complex-mission subtask starts (train/plan_states.py), their file (train/start_states.py) and the pool's fixed
rows that train on them."""

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.constants import DONE, KEY
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train import evaluate as ev
from train.executors import oracle_policy
from train import plan_states as ps
from train import ppo
from train import start_states as ss

EPISODES = 12


@pytest.fixture(scope="module")
def starts(tmp_path_factory):
    """The hand-overs of 12 complex missions (symbolic planner + oracle), saved and loaded back."""
    states, summary, history = ps.collect(EPISODES, seed=3, chunk=EPISODES, log=lambda *_: None)
    path = ss.save(tmp_path_factory.mktemp("starts") / "starts.npz", states, summary, history)
    return states, summary, path


@pytest.mark.slow
def test_every_episode_hands_over_its_subtasks_as_fresh_starts(starts):
    states, summary, _ = starts
    kinds = np.asarray(MISSION_KIND)[np.asarray(states.mission_id)]
    # every symbolic plan ends with "go to goal", and on these episodes the oracle finishes every plan
    # (over 20,000 it times out on 0.05%)
    assert summary["oracle_success"] == 1.0
    assert summary["starts_by_kind"]["goto_goal"] == EPISODES == (kinds == KIND_NAMES.index("goto_goal")).sum()
    assert summary["starts"] == kinds.size > EPISODES  # some missions need a key, a box or a door first
    assert np.all(np.asarray(states.step_count) == 0) and not np.any(np.asarray(states.toggled_target))
    # mid-mission states: some subtask starts with a key already in hand (toggle its locked door)
    toggles = kinds == KIND_NAMES.index("toggle")
    assert np.any(np.asarray(states.carrying[:, 0])[toggles] == KEY)


@pytest.mark.slow
def test_the_oracle_completes_every_start_as_its_own_subtask_episode(starts):
    """The snapshots are consistent worlds: each subtask is achievable from its start."""
    states, _, path = starts
    loaded, obs, _ = ss.load(path)
    result = ev.run_episodes(oracle_policy, None, jaxgrid.params_for_task("complex"), (loaded, obs), jax.random.key(0))
    assert np.all(result["reward"] > 0), np.flatnonzero(result["reward"] <= 0)


@pytest.mark.slow
def test_save_load_round_trip_and_clear_errors(starts, tmp_path):
    states, summary, path = starts
    loaded, obs, meta = ss.load(path)
    assert meta == summary
    for name, value in vars(states).items():
        np.testing.assert_array_equal(np.asarray(getattr(loaded, name)), np.asarray(value))
    assert obs.image.shape == (summary["starts"], 7, 7, 3)
    with pytest.raises(ss.StartStatesError, match="does not exist"):
        ss.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ss.StartStatesError, match="cannot read"):
        ss.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ss.StartStatesError, match="not a start-state file"):
        ss.load(tmp_path / "other.npz")


@pytest.mark.slow
def test_the_file_format_imports_neither_the_planner_nor_the_loop():
    """PPO loads start states through train/start_states.py alone."""
    code = ("import sys, train.start_states; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'planner' or m == 'train.hierarchy'))")
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root).stdout
    assert out.strip() == "[]"


@pytest.mark.slow
def test_fixed_rows_are_drawn_at_their_rate_and_never_refreshed(starts):
    states, _, path = starts
    loaded, obs, _ = ss.load(path)
    params = jaxgrid.EnvParams()
    pool = W.with_fixed_rows(W.make_pool(jax.random.key(0), params, 8), loaded, obs, 0.25)
    assert pool.size == 8 + len(loaded.step_count) and pool.fresh_rows == 8
    rows = np.asarray(W._random_rows(jax.random.key(1), pool, (20000,)))
    assert rows.min() >= 0 and rows.max() < pool.size
    assert abs((rows >= 8).mean() - 0.25) < 0.02
    assert len(np.unique(rows[rows >= 8])) == len(loaded.step_count)  # every fixed row is reachable
    refreshed = W.refresh_pool(jax.random.key(2), pool, params, 8)
    np.testing.assert_array_equal(np.asarray(refreshed.states.grid[8:]), np.asarray(pool.states.grid[8:]))
    assert (np.asarray(refreshed.states.grid[:8]) != np.asarray(pool.states.grid[:8])).any()
    only = W.with_fixed_rows(W.make_pool(jax.random.key(0), params, 8), loaded, obs, 1.0)
    assert np.all(np.asarray(W._random_rows(jax.random.key(1), only, (1000,))) >= 8)
    with pytest.raises(ValueError, match="fixed_prob"):
        W.with_fixed_rows(W.make_pool(jax.random.key(0), params, 8), loaded, obs, 0.0)


@pytest.mark.slow
def test_ppo_runner_starts_episodes_from_the_file(starts):
    """The fixed rows join the training pool, and their missions the mission table (a toggle-only
    run also meets the complex missions' go-to-goal and pickup starts)."""
    _, summary, path = starts
    cfg = ppo.PPOConfig(task="toggle", num_envs=8, num_steps=4, num_minibatches=2, pool_size=8, pool_refresh=8,
                        start_states=str(path), start_fraction=1.0)  # fmt: skip
    fns = ppo.make_update(cfg)
    loaded, _, _ = ss.load(path)
    assert set(np.unique(loaded.mission_id)) <= set(fns.mission_ids.tolist())
    assert set(ppo.task_mission_ids(cfg.env_params()).tolist()) <= set(fns.mission_ids.tolist())
    runner = fns.init_runner(jax.random.key(0))
    assert runner.pool.size == 8 + summary["starts"]
    # with fraction 1 every env starts on a loaded state, and an env that ends its episode restarts on one
    file_grids = np.asarray(loaded.grid).reshape(len(loaded.grid), -1)
    on_file = lambda grids: all((file_grids == g).all(axis=1).any() for g in np.asarray(grids).reshape(8, -1))  # noqa: E731
    assert on_file(runner.env.env.grid)
    done = jnp.full(8, DONE, jnp.int32)
    stepped, *_ = W.vec_train_step(jax.random.key(1), runner.env, done, cfg.env_params(), runner.pool)
    assert np.all(np.asarray(stepped.env.step_count) == 0) and on_file(stepped.env.grid)
    with pytest.raises(ValueError, match="start_fraction"):
        ppo.PPOConfig(start_states=str(path), start_fraction=1.5)


@pytest.mark.slow
def test_ppo_runner_with_the_history_starts_with_it_and_does_not_checkpoint_it(starts, tmp_path):
    from train.ppo_update import runner_state, with_runner_state

    _, summary, path = starts
    cfg = ppo.PPOConfig(task="toggle", num_envs=8, num_steps=4, num_minibatches=2, pool_size=8, pool_refresh=8,
                        start_states=str(path), start_fraction=1.0, start_history=True)  # fmt: skip
    fns = ppo.make_update(cfg)
    runner = fns.init_runner(jax.random.key(0))
    image, _ = runner.pool.history
    assert image.shape == (8 + summary["starts"], ps.HISTORY, 7, 7, 3) and not np.asarray(image[:8]).any()
    assert np.asarray(runner.env.obs.image[:, :-1]).any()  # some envs start after a hand-over, with older frames
    saved = runner_state(runner)
    assert saved["pool"]["history"] is None  # constant, from the file: a checkpoint does not carry ~100 MB of it
    restored = fns.with_pool_history(with_runner_state(fns.abstract_runner(), saved))  # what --resume does
    for got, want in zip(restored.pool.history, runner.pool.history):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    np.testing.assert_array_equal(np.asarray(restored.pool.states.grid), np.asarray(runner.pool.states.grid))
    plain = ss.save(tmp_path / "plain.npz", *ss.load(path)[::2])
    with pytest.raises(ss.StartStatesError, match="no frame history"):
        ppo.make_update(cfg.replace(start_states=str(plain)))


def test_collection_keys_differ_from_the_eval_keys():
    a = jax.random.key_data(ps.collection_keys(4, ev.EVAL_SEED))
    b = jax.random.key_data(ev.eval_keys("complex", 4))
    assert not jnp.any(jnp.all(a == b, axis=-1))


@pytest.mark.slow
def test_each_start_keeps_the_frames_the_loops_stack_held_before_it(starts, tmp_path):
    """The history of a hand-over: zero frames before an episode's first subtask, and after a `done` (which changes
    nothing in the world) the newest frame is the start's own view; a reset puts it under the stack's newest frame."""
    states, _, path = starts
    loaded, obs, _ = ss.load(path)
    image, direction = ss.load_history(path)
    assert image.shape == (len(loaded.step_count), ps.HISTORY, 7, 7, 3) and direction.shape == image.shape[:2] + (4,)
    first = ~image.reshape(len(image), -1).any(axis=1)  # no frame before it: an episode's first subtask
    assert first.sum() == EPISODES
    np.testing.assert_array_equal(image[~first, -1], obs.image[~first])
    np.testing.assert_array_equal(direction[~first, -1].argmax(-1), obs.direction[~first])
    assert np.all(direction[~first, -1].sum(-1) == 1) and not direction[first].any()
    # the pool resets into them, padded with zero frames where the stack is longer than the history
    pool = W.with_fixed_rows(W.make_pool(jax.random.key(0), jaxgrid.EnvParams(), 8), loaded, obs, 1.0, (image, direction))
    def rows_of(env):  # the file row each env started from (its world and place)
        return [int(np.flatnonzero((np.asarray(loaded.grid) == g).all(axis=(1, 2, 3)) &
                                   (np.asarray(loaded.agent_pos) == p).all(axis=1))[0])
                for g, p in zip(np.asarray(env.env.grid), np.asarray(env.env.agent_pos))]  # fmt: skip

    def assert_started_with_its_history(env, frames):
        rows, kept = rows_of(env), min(frames - 1, ps.HISTORY)
        want = np.zeros((64, frames - 1, 7, 7, 3), np.uint8)
        want[:, frames - 1 - kept :] = image[rows, -kept:]
        np.testing.assert_array_equal(np.asarray(env.obs.image[:, :-1]), want)
        np.testing.assert_array_equal(np.asarray(env.obs.image[:, -1]), obs.image[rows])

    for frames in (4, ps.HISTORY + 3):
        env = W.vec_train_reset(jax.random.key(1), pool, 64, frames)
        assert_started_with_its_history(env, frames)
        # an episode that ends restarts the same way (the older frames from the new row, not the old episode)
        stepped, *_ = W.vec_train_step(jax.random.key(2), env, jnp.full(64, DONE, jnp.int32), jaxgrid.params_for_task("complex"),
                                       pool)  # fmt: skip
        assert np.all(np.asarray(stepped.env.step_count) == 0)
        assert_started_with_its_history(stepped, frames)
    with pytest.raises(ValueError, match="does not fit"):
        W.with_fixed_rows(W.make_pool(jax.random.key(0), jaxgrid.EnvParams(), 8), loaded, obs, 1.0, (image[1:], direction[1:]))
    # a file without a history says so when a run asks for it
    plain = ss.save(tmp_path / "plain.npz", loaded, {})
    with pytest.raises(ss.StartStatesError, match="no frame history"):
        ss.load_history(plain)
