"""train/explorer.py: the expert that plans on what it has seen. Its view is the observation's, what it has
not seen cannot change its choice, with everything seen it is the oracle, its memory keeps the window asked
for, and on generated layouts it finishes every subtask, never faster than the oracle."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxgrid_layouts import generated, take

import jaxgrid
from jaxgrid.constants import BALL, BOX, GRID_SIZE, WALL
from jaxgrid.observation import VIEW_OFFSETS, egocentric_image, visible_cells
from train import explorer as ex
from train.evaluate import eval_layouts, eval_keys, run_episodes
from train.executors import builtin_policy, oracle_policy
from train.oracle import oracle_decision

ALL = jaxgrid.params_for_task("all")
N = 48
INTERIOR = np.zeros((GRID_SIZE, GRID_SIZE), bool)
INTERIOR[1:-1, 1:-1] = True


@pytest.fixture(scope="module")
def states():
    return generated(ALL, seed=11, n=N)


@pytest.mark.slow  # the generator's and the view's compiles (~10 s)
@pytest.mark.parametrize("see_through", [True, False])
def test_visible_cells_are_the_cells_the_observation_shows(states, see_through):
    vis = jax.jit(jax.vmap(visible_cells, in_axes=(0, None)), static_argnums=1)(states, see_through)
    image = jax.jit(jax.vmap(egocentric_image, in_axes=(0, None)), static_argnums=1)(states, see_through)
    for i in range(N):
        s = take(states, i)
        cells = np.asarray(s.agent_pos) + VIEW_OFFSETS[int(s.agent_dir)]  # (7, 7, 2) world cells of the view
        inside = ((cells >= 0) & (cells < GRID_SIZE)).all(-1)
        expected = np.zeros((GRID_SIZE, GRID_SIZE), bool)
        # every encoded cell has a type >= 1, so a hidden cell is exactly a zero in the image
        expected[cells[inside][:, 0], cells[inside][:, 1]] = image[i][inside][:, 0] != 0
        np.testing.assert_array_equal(vis[i], expected)
        assert vis[i].sum() == (inside.sum() if see_through else (image[i][inside][:, 0] != 0).sum())


def _remembered(states, window=4):
    return jax.vmap(lambda s: ex.remember(ex.initial_memory(window), s, window))(states)


_decide = jax.jit(jax.vmap(ex.explorer_decision))
_oracle = jax.jit(jax.vmap(oracle_decision))


@pytest.mark.slow  # compiles both searches
def test_with_everything_seen_it_is_the_oracle(states):
    full = jnp.ones((N, 1, GRID_SIZE, GRID_SIZE), bool)
    action, allowed = _decide(states, full)
    o_action, o_allowed = _oracle(states)
    np.testing.assert_array_equal(action, o_action)
    np.testing.assert_array_equal(allowed, o_allowed)


@pytest.mark.slow
def test_what_it_has_not_seen_does_not_change_its_choice(states):
    memory = _remembered(states)
    unseen = ~np.asarray(memory).any(1) & INTERIOR
    assert unseen.any(axis=(1, 2)).all()
    before = _decide(states, memory)
    rng = np.random.default_rng(0)
    grid = np.array(states.grid)
    junk = rng.choice([WALL, BALL, BOX], size=unseen.shape)
    grid[unseen] = np.stack([junk[unseen], rng.integers(0, 6, unseen.sum()), np.zeros(unseen.sum(), int)], -1)
    after = _decide(states.replace(grid=jnp.asarray(grid)), memory)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])
    # and the oracle, which sees it all, does change on some of them (so the perturbation reached its plans)
    assert np.any(np.asarray(_oracle(states.replace(grid=jnp.asarray(grid)))[0]) != np.asarray(_oracle(states)[0]))


def test_memory_keeps_its_window():
    s = take(generated(ALL, seed=3, n=1), 0)
    views = []
    for window in (0, 2):
        m = ex.initial_memory(window)
        for turn in range(4):
            st = s.replace(agent_dir=jnp.int32(turn))
            m = ex.remember(m, st, window)
            if window == 0:
                views.append(np.asarray(visible_cells(st)))
        expected = np.any(views if window == 0 else views[2:], axis=0)
        np.testing.assert_array_equal(np.asarray(m).any(0), expected)
    with pytest.raises(ValueError, match="window"):
        ex.initial_memory(-1)


@pytest.mark.slow  # one compile of the episode loop per policy (~15 s)
def test_it_finishes_generated_subtasks_never_faster_than_the_oracle():
    layouts = eval_layouts(ALL, eval_keys("all", 96, seed=5))
    oracle = run_episodes(oracle_policy, None, ALL, layouts, jax.random.key(0))
    everything = run_episodes(builtin_policy("explorer-all", ALL), None, ALL, layouts, jax.random.key(0))
    window = run_episodes(builtin_policy("explorer", ALL), None, ALL, layouts, jax.random.key(0))
    assert (everything["reward"] > 0).all()  # remembering every view, it finds every target
    assert (everything["length"] >= oracle["length"]).all() and (window["length"] >= oracle["length"]).all()
    assert everything["length"].sum() > oracle["length"].sum()  # it does search
    assert window["reward"].mean() > 0.75 and window["length"].sum() >= everything["length"].sum()


@pytest.mark.slow  # two episode-loop compiles
def test_the_memory_benchmark_rows(capsys):
    from benchmarks import explorer_memory as em

    records = em.measure(["goto_goal"], [0], episodes=16, log=lambda m: None)
    assert [(r["task"], r["expert"], r["window_views"]) for r in records] == [
        ("goto_goal", "oracle", None), ("goto_goal", "explorer, every view", 0)]
    oracle, explorer = records
    assert explorer["reward_x100"] <= oracle["reward_x100"] and explorer["success_pct"] == 100.0
    table = em.format_table(records)
    assert "explorer, every view" in table and f"{oracle['reward_x100']:.1f}" in table
    with pytest.raises(SystemExit):
        em.main(["--windows", "-1"])
    assert "--windows" in capsys.readouterr().err
