"""Parity with the real `minigrid` package: the same layouts, stepped in both, agree cell for cell.

Our env runs in hierarchical semantics (done is a no-op, stepping onto the goal pays
R(n)), which is exactly MiniGrid's reward rule, so everything is comparable: the full
grid, box contents, image, direction, carried object, reward (as float32), terminated
and truncated, at every step until the episode ends.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("minigrid")

from minigrid_mirror import MirrorEnv, box_contents_grid, carried_code, step_mirrored  # noqa: E402

import jaxgrid  # noqa: E402
from jaxgrid.constants import EMPTY, NUM_ACTIONS  # noqa: E402
from jaxgrid.observation import observe  # noqa: E402

# Random streams biased towards the interactions that change the world.
ACTION_PROBS = np.array([0.14, 0.14, 0.30, 0.13, 0.10, 0.14, 0.05])
STREAM_LEN = 200

CONFIGS = {
    # name: (params, number of layouts)
    "subtask-see": (jaxgrid.EnvParams(room_counts=(1, 2, 3, 4), hierarchical=True, max_steps=250), 110),
    "subtask-occl": (
        jaxgrid.EnvParams(room_counts=(1, 2, 3, 4), hierarchical=True, see_through_walls=False, max_steps=250),
        110,
    ),
    "complex-see": (jaxgrid.params_for_task("complex", hierarchical=True, max_steps=121), 100),
    "complex-occl": (
        jaxgrid.params_for_task("complex", hierarchical=True, see_through_walls=False, max_steps=250, decoy_doors=True),
        110,
    ),
    "complex-keykept": (
        jaxgrid.params_for_task("complex", hierarchical=True, see_through_walls=False, key_used_up=False),
        80,
    ),
}


_generate_batch = jax.jit(jax.vmap(jaxgrid.generate, in_axes=(0, None)), static_argnums=1)
_observe_batch = jax.jit(jax.vmap(observe, in_axes=(0, None)), static_argnums=1)


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a), np.asarray(b))


def _rollout(params, n_layouts, seed):
    """Layouts with random start step counts, and our env's trajectory under fixed action streams."""
    key = jax.random.key(seed)
    k_layout, k_steps, k_actions = jax.random.split(key, 3)
    states = _generate_batch(jax.random.split(k_layout, n_layouts), params)
    states = states.replace(step_count=jax.random.randint(k_steps, (n_layouts,), 0, 40))
    actions = jax.random.choice(k_actions, NUM_ACTIONS, (STREAM_LEN, n_layouts), p=jnp.asarray(ACTION_PROBS))

    def body(states, action):
        states, obs, reward, terminated, truncated, _ = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))(
            None, states, action, params
        )
        return states, (states, obs, reward, terminated, truncated)

    first_obs = _observe_batch(states, params.see_through_walls)
    _, traj = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(states, actions)
    return states, first_obs, np.asarray(actions), jax.tree.map(np.asarray, traj)


def _take(tree, *index):
    return jax.tree.map(lambda x: x[index], tree)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_stepping_matches_minigrid(name):
    params, n_layouts = CONFIGS[name]
    states, first_obs, actions, (traj_states, traj_obs, rewards, terms, truncs) = _rollout(params, n_layouts, seed=7)
    compared_steps = 0
    for i in range(n_layouts):
        env = MirrorEnv(_take(states, i), params.max_steps, params.see_through_walls)
        obs = env.load()
        np.testing.assert_array_equal(obs["image"], np.asarray(first_obs.image[i]), err_msg=f"{name} layout {i} t=0")
        for t in range(STREAM_LEN):
            action = int(actions[t, i])
            obs, reward, terminated, truncated = step_mirrored(env, action, params.key_used_up)
            where = f"{name} layout {i} step {t} action {jaxgrid.ACTION_NAMES[action]}"
            ours = _take(traj_states, t, i)
            assert _same(env.grid.encode(), ours.grid), f"grid, {where}"
            assert _same(box_contents_grid(env), ours.box_contents), f"boxes, {where}"
            assert _same(obs["image"], traj_obs.image[t, i]), f"image, {where}"
            assert obs["direction"] == traj_obs.direction[t, i], where
            assert carried_code(env) == tuple(int(v) for v in ours.carrying[:2]), where
            assert tuple(env.agent_pos) == tuple(int(v) for v in ours.agent_pos), where
            assert np.float32(reward) == rewards[t, i], f"reward {reward!r} vs {rewards[t, i]!r}, {where}"
            assert terminated == bool(terms[t, i]), where
            assert truncated == bool(truncs[t, i]), where
            compared_steps += 1
            if terminated or truncated:
                break
    # The streams must really exercise the world: most layouts run long episodes.
    assert compared_steps > 60 * n_layouts


def test_parity_streams_exercise_interactions():
    """The biased streams pick up, drop, open boxes and unlock doors often enough to matter."""
    params, n_layouts = CONFIGS["complex-see"]
    states, _, actions, (traj_states, _, _, _, _) = _rollout(params, n_layouts, seed=7)
    carried = traj_states.carrying[..., 0] > 0
    locked_before = (np.asarray(states.grid)[..., 2] == 2).sum()
    locked_after = (traj_states.grid[-1][..., 2] == 2).sum()
    boxes_before = (np.asarray(states.grid)[..., 0] == 7).sum()
    boxes_after = (traj_states.grid[-1][..., 0] == 7).sum()
    assert carried.any(axis=0).mean() > 0.3
    assert boxes_after < boxes_before
    assert locked_after <= locked_before


@pytest.mark.parametrize("see_through_walls", [True, False])
def test_view_pose_sweep_matches_minigrid(see_through_walls):
    """Every free cell x every direction, on layouts of every room count, in both view modes."""
    n_seen = 0
    params = jaxgrid.EnvParams(room_counts=(1, 2, 3, 4), see_through_walls=see_through_walls)
    layouts = _generate_batch(jax.random.split(jax.random.key(100), 24), params)
    rooms = np.asarray(layouts.n_rooms)
    for n_rooms in (1, 2, 3, 4):
        for i in np.flatnonzero(rooms == n_rooms)[:2]:
            state = _take(layouts, i)
            grid = np.asarray(state.grid)
            # Every in-grid pose is computed (one fixed batch shape, one compile); free ones are compared.
            poses = [(x, y, d) for x in range(11) for y in range(11) for d in range(4)]
            pos = jnp.array([p[:2] for p in poses], jnp.int32)
            dirs = jnp.array([p[2] for p in poses], jnp.int32)
            batch = jax.vmap(lambda p, d: state.replace(agent_pos=p, agent_dir=d))(pos, dirs)
            images = np.asarray(_observe_batch(batch, see_through_walls).image)
            env = MirrorEnv(state, params.max_steps, see_through_walls)
            env.load()
            poses = [(k, p) for k, p in enumerate(poses) if grid[p[0], p[1], 0] == EMPTY]
            for k, (x, y, d) in poses:
                env.agent_pos, env.agent_dir = (x, y), d
                assert _same(env.gen_obs()["image"], images[k]), f"{n_rooms} rooms, pose {x, y, d}"
            n_seen += len(poses)
    assert n_seen > 4 * 4 * 2 * 60
