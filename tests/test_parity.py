"""Parity with the real `minigrid` package: the same layouts, stepped in both, agree cell for cell.

Our env runs in hierarchical semantics (done is a no-op, stepping onto the goal pays
R(n)), which is exactly MiniGrid's reward rule, so everything is comparable: the full
grid, box contents, image, direction, carried object, reward (as float32), terminated
and truncated, at every step until the episode ends.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("minigrid")

from minigrid_mirror import MirrorEnv, carried_code, grid_codes, step_mirrored  # noqa: E402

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


@functools.partial(jax.jit, static_argnums=(0, 1))
def _start(params, n_layouts, key):
    """Layouts with random start step counts, and the fixed action streams (one compile per config)."""
    k_layout, k_steps, k_actions = jax.random.split(key, 3)
    states = jax.vmap(jaxgrid.generate, in_axes=(0, None))(jax.random.split(k_layout, n_layouts), params)
    states = states.replace(step_count=jax.random.randint(k_steps, (n_layouts,), 0, 40))
    actions = jax.random.choice(k_actions, NUM_ACTIONS, (STREAM_LEN, n_layouts), p=jnp.asarray(ACTION_PROBS))
    return states, actions


@functools.partial(jax.jit, static_argnums=0)
def _trajectory(params, states, actions):
    """Our env's first observation and its whole trajectory under the action streams, as one scan."""
    step = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))

    def body(states, action):
        states, obs, reward, terminated, truncated, _ = step(None, states, action, params)
        return states, (states, obs, reward, terminated, truncated)

    first_obs = jax.vmap(observe, in_axes=(0, None))(states, params.see_through_walls)
    return first_obs, jax.lax.scan(body, states, actions)[1]


@functools.cache
def _layouts(name):
    params, n_layouts = CONFIGS[name]
    states, actions = _start(params, n_layouts, jax.random.key(7))
    return states, actions


@functools.cache
def _rollout(name):
    """(start states, first obs, actions, (states, obs, reward, terminated, truncated) per step), as numpy;
    cached, so the tests that read one config's trajectory share it."""
    params, _ = CONFIGS[name]
    states, actions = _layouts(name)
    first_obs, traj = _trajectory(params, states, actions)
    return jax.tree.map(np.asarray, (states, first_obs, actions, traj))


def _take(tree, *index):
    return jax.tree.map(lambda x: x[index], tree)


def _minigrid_episode(env, actions, key_used_up):
    """Step the real minigrid through `actions` until its episode ends; what it shows after every step."""
    seen = {k: [] for k in ("grid", "boxes", "image", "direction", "carrying", "agent_pos", "reward", "terminated",
                            "truncated")}  # fmt: skip
    for action in actions:
        obs, reward, terminated, truncated = step_mirrored(env, int(action), key_used_up)
        grid, boxes = grid_codes(env)
        for k, v in (("grid", grid), ("boxes", boxes), ("image", obs["image"]),
                     ("direction", obs["direction"]), ("carrying", carried_code(env)), ("agent_pos", env.agent_pos),
                     ("reward", np.float32(reward)), ("terminated", terminated), ("truncated", truncated)):  # fmt: skip
            seen[k].append(v)
        if terminated or truncated:
            break
    return {k: np.asarray(v) for k, v in seen.items()}


@pytest.mark.slow  # ~100 episodes per config stepped in Python minigrid
@pytest.mark.parametrize("name", list(CONFIGS))
def test_stepping_matches_minigrid(name):
    """Every step of every stream: minigrid's world and ours agree (compared per step, after the episode)."""
    params, n_layouts = CONFIGS[name]
    states, first_obs, actions, (traj_states, traj_obs, rewards, terms, truncs) = _rollout(name)
    compared_steps = 0
    for i in range(n_layouts):
        env = MirrorEnv(_take(states, i), params.max_steps, params.see_through_walls)
        obs = env.load()
        np.testing.assert_array_equal(obs["image"], first_obs.image[i], err_msg=f"{name} layout {i} t=0")
        theirs = _minigrid_episode(env, actions[:, i], params.key_used_up)
        n = len(theirs["reward"])
        ours = {
            "grid": traj_states.grid[:n, i], "boxes": traj_states.box_contents[:n, i], "image": traj_obs.image[:n, i],
            "direction": traj_obs.direction[:n, i], "carrying": traj_states.carrying[:n, i, :2],
            "agent_pos": traj_states.agent_pos[:n, i], "reward": rewards[:n, i], "terminated": terms[:n, i],
            "truncated": truncs[:n, i],
        }  # fmt: skip
        # per field, whether each step agrees; the first disagreeing step names its fields
        agree = {k: (theirs[k] == ours[k]).reshape(n, -1).all(axis=1) for k in ours}
        bad = np.flatnonzero(~np.logical_and.reduce(list(agree.values())))
        if bad.size:
            t = int(bad[0])
            fields = [k for k in agree if not agree[k][t]]
            where = f"{name} layout {i} step {t} action {jaxgrid.ACTION_NAMES[int(actions[t, i])]}"
            pytest.fail(f"{', '.join(fields)} differ at {where}: minigrid {[theirs[k][t] for k in fields]!r}, "
                        f"ours {[ours[k][t] for k in fields]!r}")
        compared_steps += n
    # The streams must really exercise the world: most layouts run long episodes.
    assert compared_steps > 60 * n_layouts


@pytest.mark.slow  # reads the stepping tests' trajectory (computes it when run alone)
def test_parity_streams_exercise_interactions():
    """The biased streams pick up, drop, open boxes and unlock doors often enough to matter."""
    states, _, _, (traj_states, _, _, _, _) = _rollout("complex-see")
    carried = traj_states.carrying[..., 0] > 0
    locked_before = (np.asarray(states.grid)[..., 2] == 2).sum()
    locked_after = (traj_states.grid[-1][..., 2] == 2).sum()
    boxes_before = (np.asarray(states.grid)[..., 0] == 7).sum()
    boxes_after = (traj_states.grid[-1][..., 0] == 7).sum()
    assert carried.any(axis=0).mean() > 0.3
    assert boxes_after < boxes_before
    assert locked_after <= locked_before


@functools.partial(jax.jit, static_argnums=3)
def _pose_images(state, pos, dirs, see_through_walls):
    """The view from each (position, direction) of one layout."""
    return jax.vmap(lambda p, d: observe(state.replace(agent_pos=p, agent_dir=d), see_through_walls).image)(pos, dirs)


@pytest.mark.slow
@pytest.mark.parametrize("see_through_walls", [True, False])
def test_view_pose_sweep_matches_minigrid(see_through_walls):
    """Every free cell x every direction, on layouts of every room count, in both view modes."""
    n_seen = 0
    # the stepping tests' layouts (room counts 1-4, this view mode), so the generator compiles once for both
    name = "subtask-see" if see_through_walls else "subtask-occl"
    params, _ = CONFIGS[name]
    layouts = jax.tree.map(np.asarray, _layouts(name)[0])
    # Every in-grid pose is computed (one fixed batch shape, one compile); free ones are compared.
    poses = [(x, y, d) for x in range(11) for y in range(11) for d in range(4)]
    pos = jnp.array([p[:2] for p in poses], jnp.int32)
    dirs = jnp.array([p[2] for p in poses], jnp.int32)
    for n_rooms in (1, 2, 3, 4):
        for i in np.flatnonzero(layouts.n_rooms == n_rooms)[:2]:
            state = _take(layouts, i)
            images = np.asarray(_pose_images(state, pos, dirs, see_through_walls))
            env = MirrorEnv(state, params.max_steps, see_through_walls)
            env.load()
            free = [(k, p) for k, p in enumerate(poses) if state.grid[p[0], p[1], 0] == EMPTY]
            for k, (x, y, d) in free:
                env.agent_pos, env.agent_dir = (x, y), d
                assert np.array_equal(env.gen_obs()["image"], images[k]), f"{n_rooms} rooms, pose {x, y, d}"
            n_seen += len(free)
    assert n_seen > 4 * 4 * 2 * 60
