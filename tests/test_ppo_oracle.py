"""The BFS oracle: exact shortest rewards on hand-built states for every subtask kind, and a
100% success rate on generated complex missions."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxgrid
from jaxgrid.build import build_state
from jaxgrid.scene import Door
from train.evaluate import eval_keys, eval_layouts, run_episodes, summarize
from train.executors import oracle_policy

PARAMS = jaxgrid.EnvParams()  # stepping semantics only: the hand-built states bring their own layouts


def R(n, max_steps=121):
    return float(np.float32(1 - 0.9 * (n / max_steps)))


def two_rooms(mission, locked=False, objects=(), agent=((3, 5), 0)):
    return build_state(
        n_rooms=2,
        doors=[Door(("left", "right"), "red", locked=locked)],
        door_cells=[(5, 5)],
        objects=list(objects),
        agent=agent,
        mission=mission,
    )


def one_room(mission, objects, agent):
    return build_state(n_rooms=1, objects=objects, agent=agent, mission=mission)


# (name, state, expected number of steps of the shortest success; None = only success is checked)
CASES = [
    # face the ball two cells ahead: forward x2, done
    ("goto_object", one_room("go to red ball", [("red ball", (5, 2)), ("goal", (8, 8))], ((2, 2), 0)), 3),
    # the key is straight below: turn right, forward x2, pickup, done
    ("pickup", one_room("pick up blue key", [("blue key", (2, 5)), ("goal", (8, 8))], ((2, 2), 0)), 5),
    # turn left to face the box above, toggle (it opens into its key), done
    ("toggle_box", one_room("toggle green box", [("green box", (2, 1), "key"), ("goal", (8, 8))], ((2, 2), 0)), 3),
    # forward to the closed door, toggle it open, done
    ("toggle_door", two_rooms("toggle red door", objects=[("goal", (8, 8))]), 3),
    # through a closed door: forward, toggle, forward x3 onto the goal
    ("goto_goal_closed_door", two_rooms("go to goal", objects=[("goal", (7, 5))]), 5),
    # the ball is behind the agent in the other room: the route turns and opens the door
    ("goto_object_other_room", two_rooms("go to green ball", objects=[("green ball", (8, 5)), ("goal", (8, 8))],
                                         agent=((3, 5), 2)), 8),
    # complex: the goal is behind a locked red door whose key sits in a red box in the agent's room
    (
        "complex_boxed_key",
        two_rooms("go to goal", locked=True, objects=[("red box", (2, 2), "key"), ("goal", (8, 8))]),
        None,
    ),
    # complex: a loose key; a useless ball beside the start
    (
        "complex_loose_key",
        two_rooms("go to goal", locked=True, objects=[("red key", (1, 9)), ("blue ball", (3, 6)), ("goal", (6, 1))]),
        None,
    ),
]


@pytest.fixture(scope="module")
def hand_results():
    states = jax.tree.map(lambda *xs: np.stack(xs), *[case[1] for case in CASES])
    obs = jax.vmap(jaxgrid.observe)(states)
    return run_episodes(oracle_policy, None, PARAMS, (states, obs), jax.random.key(0))


@pytest.mark.slow
@pytest.mark.parametrize("i", range(len(CASES)), ids=[c[0] for c in CASES])
def test_oracle_hand_built(hand_results, i):
    name, _, steps = CASES[i]
    reward, length = float(hand_results["reward"][i]), int(hand_results["length"][i])
    assert reward > 0, f"{name}: the oracle failed (episode length {length})"
    if steps is not None:
        assert length == steps, f"{name}: {length} steps, shortest is {steps}"
        assert reward == pytest.approx(R(steps))


def test_oracle_complex_opens_locked_door(hand_results):
    # the boxed-key route: to the box, toggle it, pick the key up, unlock, walk to the goal
    i = [c[0] for c in CASES].index("complex_boxed_key")
    assert 10 < int(hand_results["length"][i]) < 40


@pytest.mark.slow
def test_oracle_solves_generated_complex_layouts():
    # complex missions are where the door order is greedy; the four subtasks are exact (above)
    task = "complex"
    params = jaxgrid.params_for_task(task)
    layouts = eval_layouts(params, eval_keys(task, 128))
    rows = summarize(run_episodes(oracle_policy, None, params, layouts, jax.random.key(1)))
    for row in rows:
        assert row["success_pct"] == 100.0, row
        assert row["reward_x100"] > 85, row


@pytest.mark.slow
def test_early_stopped_sweeps_give_the_fixed_points_action_and_shortest_set():
    """The oracle stops its distance sweeps once the agent's three successor values are exact. On
    states along random-ish walks (the oracle's path with a third of the actions random) in the
    subtask and complex worlds: its action equals the one from the sweeps' fixed point, the set of
    equally short actions from early-stopped sweeps equals the fixed point's, and the oracle's
    action is always in the set. (One walk and one compiled program serve all three checks.)"""
    import jax.numpy as jnp

    from train.oracle import oracle_action, optimal_actions

    @jax.jit
    @jax.vmap
    def decide(s):
        return (oracle_action(s), oracle_action(s, early_stop=False), optimal_actions(s),
                optimal_actions(s, early_stop=False))  # fmt: skip

    step = jax.jit(jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None)))
    ties = 0
    for task, seed in (("all", 0), ("complex", 1)):
        params = jaxgrid.params_for_task(task)
        states, _ = eval_layouts(params, jax.random.split(jax.random.key(seed), 128))
        key = jax.random.key(seed)
        for t in range(40):
            a_early, a_full, sets, sets_full = (np.asarray(x) for x in decide(states))
            np.testing.assert_array_equal(a_early, a_full, err_msg=f"{task} step {t}")
            np.testing.assert_array_equal(sets, sets_full, err_msg=f"{task} step {t}")
            assert sets[np.arange(len(a_early)), a_early].all(), f"{task} step {t}"
            ties += int((sets.sum(-1) > 1).sum())
            key, k_act, k_mix = jax.random.split(key, 3)
            random = jax.random.randint(k_act, a_full.shape, 0, jaxgrid.NUM_ACTIONS)
            action = jnp.where(jax.random.uniform(k_mix, a_full.shape) < 0.3, random, a_full).astype(jnp.int32)
            states = step(None, states, action, params)[0]
    assert ties > 0  # the walks do meet ties, so the set is more than the oracle's action


def test_optimal_actions_hand_built_ties():
    """A ball straight behind the agent: left and right are equally short, forward is not; facing
    the ball the one optimal action is done; a closed door ahead on the way: toggle, not forward."""
    from jaxgrid.constants import DONE, FORWARD, LEFT, RIGHT, TOGGLE
    from train.oracle import optimal_actions

    behind = one_room("go to red ball", [("red ball", (2, 5)), ("goal", (8, 8))], ((5, 5), 0))
    facing = one_room("go to red ball", [("red ball", (3, 5)), ("goal", (8, 8))], ((2, 5), 0))
    door = two_rooms("go to goal", objects=[("goal", (7, 5))], agent=((4, 5), 0))
    got = {name: set(np.flatnonzero(jax.jit(optimal_actions)(s))) for name, s in (("behind", behind), ("facing", facing), ("door", door))}
    assert got == {"behind": {LEFT, RIGHT}, "facing": {DONE}, "door": {TOGGLE}}, got
    assert FORWARD not in got["behind"]
