"""The functional API: shapes, dtypes, jit/vmap, subtask rewards (hand-worked), wrappers, bad input."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.build import build_state
from jaxgrid.constants import DONE, DROP, FORWARD, LEFT, PICKUP, RIGHT, TOGGLE
from jaxgrid.dynamics import reward_table
from jaxgrid.scene import Door

TRAIN = jaxgrid.EnvParams()
HIER = jaxgrid.EnvParams(hierarchical=True)


@pytest.fixture(scope="module")
def pool():
    """Eight generated layouts, shared so the generator compiles once for this module."""
    return W.make_pool(jax.random.key(0), TRAIN, 8)


_step = jax.jit(jaxgrid.step)  # compiled once per params (a pytree without leaves), not dispatched op by op


def R(n, max_steps=121):
    return float(np.float32(1 - 0.9 * (n / max_steps)))


def room(mission, carrying=None, **kw):
    """Two rooms, an unlocked closed red door at (5, 5); the agent at (3, 5) facing +x (the door cell
    is two steps ahead); a blue box with a key in front-left, a yellow ball, the goal far left."""
    return build_state(
        n_rooms=2,
        doors=[Door(("left", "right"), "red", locked=kw.pop("locked", False))],
        door_cells=[(5, 5)],
        objects=[("blue box", (4, 4), "key"), ("yellow ball", (3, 4)), ("goal", (1, 8)), ("red key", (2, 5))],
        agent=((3, 5), 0),
        mission=mission,
        carrying=carrying,
        **kw,
    )


def run(state, actions, params=TRAIN):
    out = []
    for a in actions:
        state, obs, reward, terminated, truncated, info = _step(None, state, a, params)
        out.append((float(reward), bool(terminated), bool(truncated), {k: bool(v) for k, v in info.items()}))
    return state, out


@pytest.mark.slow
def test_observation_shapes_and_dtypes(pool):
    state, obs = W.reset_from_pool(jax.random.key(0), pool)
    chex.assert_shape(obs.image, (7, 7, 3))
    chex.assert_type(obs.image, jnp.uint8)
    chex.assert_shape(obs.direction, ())
    chex.assert_shape(obs.mission, (32,))
    chex.assert_type([obs.direction, obs.mission, obs.mission_id], jnp.int32)
    assert jaxgrid.detokenize(obs.mission) == jaxgrid.MISSIONS[int(obs.mission_id)]
    state, obs, reward, terminated, truncated, info = _step(None, state, FORWARD, TRAIN)
    chex.assert_type(reward, jnp.float32)
    chex.assert_shape([reward, terminated, truncated], ())


@pytest.mark.slow
def test_jit_vmap_without_retracing():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def rollout(keys, actions):
        states, _ = jax.vmap(jaxgrid.reset, in_axes=(0, None))(keys, TRAIN)
        step = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))

        def body(states, a):
            states, obs, reward, *_ = step(None, states, a, TRAIN)
            return states, reward

        return jax.lax.scan(body, states, actions)

    for seed in range(3):
        keys = jax.random.split(jax.random.key(seed), 16)
        actions = jax.random.randint(jax.random.key(seed + 9), (5, 16), 0, 7)
        states, rewards = rollout(keys, actions)
        chex.assert_shape(rewards, (5, 16))
        chex.assert_shape(states.grid, (16, 11, 11, 3))


def test_reward_table_is_minigrids_float():
    table = reward_table(121)
    assert table[0] == 1.0 and table[121] == np.float32(0.1)
    assert table[17] == np.float32(1 - 0.9 * (17 / 121))


def test_goto_object_pays_when_facing_target_and_done():
    state = room("go to yellow ball")
    _, out = run(state, [LEFT, DONE])  # face (3, 4): the yellow ball
    assert out[1][:2] == (R(2), True) and out[1][3]["subtask_success"]
    _, out = run(room("go to yellow ball"), [DONE])  # facing an empty cell
    assert out[0][:2] == (0.0, True)
    _, out = run(room("go to red door"), [FORWARD, DONE])  # facing the door from (4, 5)
    assert out[1][0] == R(2)


def test_toggle_needs_an_effect_then_done():
    _, out = run(room("toggle red door"), [FORWARD, TOGGLE, RIGHT, DONE])
    assert out[3][:2] == (R(4), True)  # reward counted at the done step
    _, out = run(room("toggle red door"), [FORWARD, DONE])
    assert out[1][:2] == (0.0, True)
    # A locked door without its key does not change: no success.
    _, out = run(room("toggle red door", locked=True), [FORWARD, TOGGLE, DONE])
    assert out[2][:2] == (0.0, True)
    # With the key it opens, and the key is used up.
    state, out = run(room("toggle red door", locked=True, carrying="red key"), [FORWARD, TOGGLE])
    assert int(state.carrying[0]) == 0 and int(state.grid[5, 5, 2]) == 0
    state, out = run(room("toggle red door", locked=True, carrying="red key"), [FORWARD, TOGGLE, DONE])
    assert out[2][0] == R(3)
    # The used-up key is a parameter.
    state, _ = run(room("toggle red door", locked=True, carrying="red key"), [FORWARD, TOGGLE],
                   TRAIN.replace(key_used_up=False))
    assert int(state.carrying[0]) == 5 and int(state.grid[5, 5, 2]) == 0


def test_toggle_box_reveals_its_key():
    state = room("toggle blue box")
    state = state.replace(agent_pos=jnp.array([4, 5]), agent_dir=jnp.int32(3))  # below the box, facing it
    state, out = run(state, [TOGGLE, DONE])
    assert out[1][0] == R(2)
    assert tuple(int(v) for v in state.grid[4, 4]) == (5, 2, 0)  # the blue key is where the box was


def test_pickup_needs_the_target_in_hand_at_done():
    _, out = run(room("pick up yellow ball"), [LEFT, PICKUP, RIGHT, DONE])
    assert out[3][:2] == (R(4), True)
    _, out = run(room("pick up yellow ball"), [LEFT, PICKUP, DROP, DONE])  # dropped before done
    assert out[3][:2] == (0.0, True)
    _, out = run(room("pick up yellow ball", carrying="green key"), [LEFT, PICKUP, DONE])  # hands full
    assert out[2][:2] == (0.0, True)


def test_goal_pays_only_its_own_subtask_in_training():
    to_goal = [RIGHT, FORWARD, FORWARD, FORWARD, RIGHT, FORWARD, FORWARD]  # (3,5) -> (3,8) -> (1,8)
    _, out = run(room("go to goal"), to_goal)
    assert out[-1][:2] == (R(7), True) and not any(o[1] for o in out[:-1])
    _, out = run(room("go to yellow ball"), to_goal)
    assert out[-1][:2] == (0.0, True)
    _, out = run(room("go to goal"), [DONE])  # premature done
    assert out[0][:2] == (0.0, True)


def test_hierarchical_done_hands_back_and_goal_always_pays():
    state, out = run(room("go to yellow ball"), [LEFT, DONE, RIGHT, DONE], HIER)
    assert [o[1] for o in out] == [False] * 4
    assert out[1][3]["subtask_success"] and not out[3][3]["subtask_success"]
    assert out[3][3]["done_action"] and int(state.step_count) == 4
    state, _ = jaxgrid.set_mission(state, jaxgrid.mission_id("go to goal"), HIER)
    _, out = run(state, [RIGHT, FORWARD, FORWARD, FORWARD, RIGHT, FORWARD, FORWARD], HIER)
    assert out[-1][:2] == (R(11), True)


def test_set_mission_clears_toggle_progress():
    state, _ = run(room("toggle red door"), [FORWARD, TOGGLE], HIER)
    assert bool(state.toggled_target)
    state, obs = jaxgrid.set_mission(state, jaxgrid.mission_id("toggle red door"), HIER)
    assert not bool(state.toggled_target) and jaxgrid.detokenize(obs.mission) == "toggle red door"


def test_truncation_at_max_steps():
    state = room("go to goal", step_count=119)
    _, out = run(state, [LEFT, LEFT])
    assert [o[2] for o in out] == [False, True] and out[1][0] == 0.0


@pytest.mark.slow
def test_frame_stack_zero_fills_and_shifts(pool):
    _, obs = W.reset_from_pool(jax.random.key(3), pool)
    stacked = W.stack_first(obs)
    chex.assert_shape(stacked.image, (4, 7, 7, 3))
    chex.assert_shape(stacked.direction, (4, 4))
    assert not stacked.image[:3].any() and not stacked.direction[:3].any()
    assert int(stacked.direction[3].argmax()) == int(obs.direction)
    pushed = W.stack_push(stacked, obs)
    assert not pushed.image[:2].any() and (pushed.image[2] == obs.image).all()
    restarted = W.stack_push(pushed, obs, restart=True)
    assert (restarted.image == stacked.image).all() and (restarted.direction == stacked.direction).all()
    long = W.stack_first(obs, frames=8)
    chex.assert_shape([long.image, long.direction], [(8, 7, 7, 3), (8, 4)])
    assert long.frames == 8 and stacked.frames == 4
    assert not long.image[:7].any() and (W.stack_push(long, obs).image[6:] == obs.image).all()
    with pytest.raises(ValueError, match="at least 1 frame"):
        W.stack_first(obs, frames=0)


@pytest.mark.slow
def test_auto_reset_draws_from_the_pool_and_refresh_rotates_it(pool):
    params = TRAIN
    state, _ = W.reset_from_pool(jax.random.key(1), pool)
    state, obs, reward, terminated, truncated, info = W.auto_reset_step(jax.random.key(2), state, DONE, params, pool)
    assert bool(terminated)
    rows = [i for i in range(8) if (np.asarray(pool.states.grid[i]) == np.asarray(state.grid)).all()]
    assert rows and int(state.step_count) == 0
    assert (np.asarray(obs.image) == np.asarray(pool.obs.image[rows[0]])).all()
    refreshed = W.refresh_pool(jax.random.key(3), pool, params, 3)
    assert int(refreshed.cursor) == 3
    changed = [(np.asarray(refreshed.states.grid[i]) != np.asarray(pool.states.grid[i])).any() for i in range(8)]
    assert changed[:3] == [True] * 3 and not any(changed[3:])


@pytest.mark.slow
def test_train_step_restarts_the_stack_and_keeps_the_final_obs(pool):
    params = TRAIN
    state = W.train_reset(jax.random.key(1), pool)
    state, obs, *_ = W.train_step(jax.random.key(2), state, LEFT, params, pool)
    assert obs.image[2].any() and obs.image[3].any()  # two real frames now
    state, obs, reward, terminated, truncated, info = W.train_step(jax.random.key(3), state, DONE, params, pool)
    assert bool(terminated)
    assert not obs.image[:3].any()  # a new episode's stack
    assert info["final_obs"].image[1:].any() and not info["final_obs"].image[0].any()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(room_counts=(5,)), "room_counts"),
        (dict(room_counts=()), "room_counts"),
        (dict(subtasks=("fly",)), "unknown subtask"),
        (dict(max_steps=0), "max_steps"),
        (dict(p_locked=1.5), "p_locked"),
    ],
)
def test_invalid_params_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        jaxgrid.EnvParams(**kwargs)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(see_through_walls="no"), TypeError, "see_through_walls must be a bool"),
        (dict(key_used_up=None), TypeError, "key_used_up must be a bool"),
        (dict(hierarchical=2), TypeError, "hierarchical must be a bool"),
        (dict(decoy_doors=1), TypeError, "decoy_doors must be a bool"),
        (dict(max_steps=True), TypeError, "max_steps must be an integer"),
        (dict(max_steps=121.0), TypeError, "max_steps must be an integer"),
        (dict(max_steps=10**9), ValueError, r"max_steps must be in \[1, 100,000\]"),
        (dict(room_counts=[2, 3]), TypeError, "room_counts must be a tuple"),
        (dict(room_counts=(True,)), ValueError, "room_counts"),
        (dict(subtasks="toggle"), TypeError, "subtasks must be a tuple"),
        (dict(p_open="0.5"), TypeError, "p_open must be a number"),
        (dict(p_locked=float("nan")), ValueError, "p_locked"),
    ],
)
def test_params_fields_are_type_checked(kwargs, error, message):
    with pytest.raises(error, match=message):
        jaxgrid.EnvParams(**kwargs)
    assert jaxgrid.EnvParams(max_steps=jaxgrid.params.MAX_STEPS_LIMIT, hierarchical=np.bool_(True)).max_steps == 100_000


ONE_ROOM = dict(n_rooms=1, objects=[("goal", (2, 2))], agent=((5, 5), 0), mission="go to goal")


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(agent=((5, 5), 5)), "agent direction must be an integer 0-3"),
        (dict(agent=((5, 5), -1)), "agent direction must be an integer 0-3"),
        (dict(agent=((5, 5), 1.0)), "agent direction must be an integer 0-3"),
        (dict(agent=((11, 3), 0)), "agent: cell"),
        (dict(objects=[("red lava", (2, 2))]), "cannot build object 'red lava'"),
        (dict(objects=[("grey agent", (2, 2))]), "cannot build object 'grey agent'"),
        (dict(objects=[("red door", (2, 2))]), "cannot build object 'red door'"),
        (dict(objects=[("red ball", (-1, 2))]), "'red ball': cell"),
        (dict(objects=[("red ball", (2, 2), "key")]), "only a box holds"),
        (dict(objects=[("red box", (2, 2), "lava")]), "only a box holds"),
        (dict(carrying="red door"), "cannot build carried object 'red door'"),
        (dict(carrying="goal"), "cannot build carried object 'goal'"),
        (dict(decoys=[("red", (10, 3))]), r"red decoy door at \(10, 3\): not inside a room"),
        (dict(decoys=[("red", (2, 2))]), r"red decoy door at \(2, 2\): the cell holds an object"),
        (dict(decoys=[("pink", (3, 3))]), "decoy door: unknown colour 'pink'"),
        (dict(objects=[(f"{c} {t}", (1 + i % 9, 1 + i // 9)) for i, (c, t) in
                       enumerate((c, t) for c in ("red", "green", "blue") for t in ("key", "ball", "box", "key", "ball"))]),
         "15 listed objects"),  # fmt: skip
    ],
)
def test_build_state_rejects_what_the_world_does_not_have(change, message):
    with pytest.raises(ValueError, match=message):
        build_state(**dict(ONE_ROOM, **change))


def test_bad_task_mission_and_colour_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown task"):
        jaxgrid.params_for_task("jump")
    with pytest.raises(ValueError, match="unknown subtask"):
        jaxgrid.mission_id("go to pink ball")
    with pytest.raises(ValueError, match="cannot build object"):
        build_state(n_rooms=1, objects=[("pink ball", (2, 2))], agent=((5, 5), 0), mission="go to goal")
    with pytest.raises(ValueError, match="vocabulary"):
        jaxgrid.tokenize("go to 3 keys")


@pytest.mark.slow
def test_vec_steps_match_per_env_steps_and_reset_from_the_pool(pool):
    params = TRAIN
    states = W.vec_train_reset(jax.random.key(1), pool, 6)
    chex.assert_shape(states.obs.image, (6, 4, 7, 7, 3))
    actions = jnp.array([DONE, LEFT, DONE, FORWARD, RIGHT, DONE])
    new, obs, reward, terminated, truncated, info = W.vec_train_step(jax.random.key(2), states, actions, params, pool)
    per_env = jax.jit(jax.vmap(lambda s, a: W.train_step(jax.random.key(0), s, a, params, pool)))(states, actions)
    np.testing.assert_array_equal(terminated, per_env[3])
    np.testing.assert_array_equal(reward, per_env[2])
    np.testing.assert_array_equal(info["final_obs"].image, per_env[5]["final_obs"].image)
    for i in np.flatnonzero(np.asarray(terminated)):
        assert int(new.env.step_count[i]) == 0 and not np.asarray(obs.image[i, :3]).any()
        assert any((np.asarray(pool.states.grid[r]) == np.asarray(new.env.grid[i])).all() for r in range(8))
    for i in np.flatnonzero(~np.asarray(terminated)):
        np.testing.assert_array_equal(obs.image[i], per_env[1].image[i])
