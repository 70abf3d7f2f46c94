"""The hierarchical loop (train/hierarchy.py) and benchmarks/hierarchical.py end to end.

Batches are 8 envs throughout, so the oracle's loop compiles once for the whole file (the
benchmark runs in this process, as in tests/test_throughput_smoke.py).
"""

import dataclasses
import importlib.util
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrid
from benchmarks import hierarchical as bench
from jaxgrid.build import build_state
from jaxgrid.constants import DONE, GOAL, LEFT
from jaxgrid.scene import Door, scene_from_state, scene_text
from planner.base import ScriptedPlanner
from planner.models import PACKAGED_ADAPTER
from planner.scene_io import canonical_text
from planner.symbolic import SymbolicPlanner
from planner.verify import verify
from train import evaluate as ev
from train.episode_log import EXECUTOR, INVALID_PLAN, TIMEOUT_FAIL, WRONG_PLAN, PlanRecord, replay
from train.executors import oracle_policy
from train.executors import Executor
from train.hierarchy import LoopConfig, run_hierarchical

PARAMS = jaxgrid.params_for_task("complex")
E = 8


# --- hand-built complex scenes (cells are (x, y); rooms: x < 5 left, y < 5 upper) -------------


def two_rooms_loose_key(**kw):
    return build_state(
        n_rooms=2, doors=[Door(("left", "right"), "red", locked=True)], door_cells=[(5, 4)],
        objects=[("goal", (2, 2)), ("red key", (8, 7)), ("blue ball", (1, 8))],
        agent=((7, 2), 1), mission="go to goal", **kw,
    )  # fmt: skip


def two_rooms_boxed_key():  # the paper's Table 3 scene
    return build_state(
        n_rooms=2, doors=[Door(("left", "right"), "grey", locked=True)], door_cells=[(5, 4)],
        objects=[("goal", (2, 2)), ("green ball", (3, 7)), ("yellow key", (1, 8)), ("grey box", (8, 2), "key"),
                 ("red key", (7, 8)), ("grey ball", (9, 6))],
        agent=((7, 2), 0), mission="go to goal",
    )  # fmt: skip


def three_rooms():  # the paper's multi_2
    return build_state(
        n_rooms=3,
        doors=[Door(("upper left", "lower left"), "red", False), Door(("upper left", "right"), "yellow", True),
               Door(("lower left", "right"), "grey", True)],
        door_cells=[(2, 5), (5, 3), (5, 7)],
        objects=[("goal", (2, 2)), ("grey box", (7, 2)), ("yellow key", (8, 8)), ("yellow ball", (9, 4))],
        agent=((7, 6), 3), mission="go to goal",
    )  # fmt: skip


def four_rooms_two_locked_doors():  # the second key lies in the room behind the first door
    return build_state(
        n_rooms=4,
        doors=[Door(("upper left", "lower left"), "red", True), Door(("upper right", "lower right"), "blue", True),
               Door(("upper left", "upper right"), "green", True), Door(("lower left", "lower right"), "purple", True)],
        door_cells=[(2, 5), (8, 5), (5, 2), (5, 8)],
        objects=[("green key", (2, 3)), ("blue key", (7, 3)), ("goal", (8, 8)), ("red ball", (3, 8))],
        agent=((1, 1), 0), mission="go to goal",
    )  # fmt: skip


def four_rooms_boxed_key():  # the paper's multi_4
    return build_state(
        n_rooms=4,
        doors=[Door(("upper left", "lower left"), "red", True), Door(("upper right", "lower right"), "yellow", False),
               Door(("upper left", "upper right"), "green", True), Door(("lower left", "lower right"), "purple", True)],
        door_cells=[(2, 5), (8, 5), (5, 2), (5, 8)],
        objects=[("green box", (1, 1), "key"), ("red box", (3, 3), "key"), ("goal", (2, 8)), ("purple key", (4, 9)),
                 ("red ball", (7, 1)), ("grey key", (9, 9)), ("blue box", (7, 7))],
        agent=((1, 3), 0), mission="go to goal",
    )  # fmt: skip


def batch(states):
    """(states, first obs) with a leading axis, as `eval_layouts` returns them."""
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    return stacked, jax.vmap(jaxgrid.observe, in_axes=(0, None))(stacked, PARAMS.see_through_walls)


STACK_PROBE = 7  # a table entry: `done` once the oldest stacked frame is a real one, else `left`


def scripted_policy(table, state, obs, key):
    """A scripted executor: env i plays table[i, t] at step t (STACK_PROBE reads the frame stack)."""
    t = jnp.minimum(state.step_count, table.shape[1] - 1)
    action = table[jnp.arange(table.shape[0]), t]
    oldest_is_real = jnp.any(obs.image[:, 0] != 0, axis=(1, 2, 3))
    return jnp.where(action == STACK_PROBE, jnp.where(oldest_is_real, DONE, LEFT), action)


class CountingPlanner:
    """Wraps a planner and keeps the scene texts it was asked about."""

    name = "counting"

    def __init__(self, inner):
        self.inner, self.texts = inner, []

    def plan(self, text):
        self.texts.append(text)
        return self.inner.plan(text)


def oracle():
    return Executor("oracle", oracle_policy)


# --- the loop ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_done_switches_subtask_and_an_exhausted_plan_is_replanned():
    layouts = batch([two_rooms_loose_key()] * E)
    table = np.full((E, PARAMS.max_steps), DONE, np.int32)
    table[1] = LEFT  # env 1 turns on the spot until the budget runs out
    planner = CountingPlanner(ScriptedPlanner("1. pick up red key\n2. toggle red door\n3. go to goal"))
    logs, timing = run_hierarchical(Executor("scripted", scripted_policy, jnp.asarray(table)), planner, verify, PARAMS,
                                    layouts, jax.random.key(0), LoopConfig(max_replans=2))  # fmt: skip
    plan = [jaxgrid.mission_id(m) for m in ("pick up red key", "toggle red door", "go to goal")]

    done_env = logs[0]  # every step is `done`: each one hands over the next subtask, each plan end asks again
    assert done_env.steps == 9 and done_env.reward == 0 and done_env.end == "plan_exhausted"
    assert done_env.actions == [DONE] * 9 and done_env.missions == plan * 3
    assert len(done_env.plans) == 3 and [p.round for p in done_env.plans] == [0, 1, 2]
    assert all(p.valid and p.valid_true for p in done_env.plans)
    assert [(o.plan, o.index, o.outcome, o.step) for o in done_env.subtasks] == [
        (p, j, "failed", 3 * p + j + 1) for p in range(3) for j in range(3)
    ]
    assert (done_env.attribution, done_env.failed_subtask, done_env.failed_kind) == (EXECUTOR, 1, "pickup")

    turning = logs[1]  # never says done: one plan, and the budget runs out on its first subtask
    assert turning.steps == PARAMS.max_steps and turning.end == "timeout" and len(turning.plans) == 1
    assert [(o.subtask, o.outcome) for o in turning.subtasks] == [("pick up red key", "timeout")]
    assert (turning.attribution, turning.failed_subtask, turning.failed_kind) == (TIMEOUT_FAIL, 1, "pickup")

    assert len(planner.texts) == 3 * (E - 1) + 1 and timing.planner_calls == len(planner.texts)
    assert timing.segments == 3  # one per planning round: every env stops at its plan's end
    assert planner.texts[0] == jaxgrid.describe(two_rooms_loose_key())


def _counting_policy_init(states):
    return jnp.zeros(states.step_count.shape, jnp.int32)


def _counting_policy_act(policy_params, state, obs, key, count):
    """A stateful executor: `done` on its 3rd and 4th steps (its own count, carried), else turn left."""
    return jnp.where((count == 2) | (count == 3), DONE, LEFT), count + 1


@pytest.mark.slow
def test_a_stateful_executor_keeps_its_memory_across_subtasks():
    layouts = batch([two_rooms_loose_key()] * E)
    planner = ScriptedPlanner("1. pick up red key\n2. toggle red door\n3. go to goal")
    executor = Executor("counting", (_counting_policy_init, _counting_policy_act))
    logs, _ = run_hierarchical(executor, planner, verify, PARAMS, layouts, jax.random.key(0), LoopConfig(max_replans=0))
    for log in logs:  # carried over the hand-over at step 3, the count says done again at step 4; never after
        assert [(o.index, o.outcome, o.step) for o in log.subtasks] == [(0, "failed", 3), (1, "failed", 4),
                                                                         (2, "timeout", PARAMS.max_steps)]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("reset_stack, frames", [(False, 4), (True, 4), (True, 8)])
def test_frame_stack_carries_over_between_subtasks_unless_reset(reset_stack, frames):
    layouts = batch([two_rooms_loose_key()] * E)
    table = jnp.full((E, PARAMS.max_steps), STACK_PROBE, jnp.int32)
    planner = ScriptedPlanner("1. pick up red key\n2. toggle red door\n3. go to goal")
    logs, _ = run_hierarchical(Executor("probe", scripted_policy, table, frames), planner, verify, PARAMS, layouts,
                               jax.random.key(0), LoopConfig(max_replans=0, reset_stack=reset_stack))  # fmt: skip
    # the episode's first stack holds frames - 1 zero frames: that many turns, then `done`; a reset stack starts over
    # at every subtask (and keeps the executor's length)
    wait = frames - 1
    expected = [LEFT] * wait + [DONE] * 3 if not reset_stack else ([LEFT] * wait + [DONE]) * 3
    assert all(log.actions == expected for log in logs)


@pytest.mark.slow
def test_oracle_and_symbolic_planner_reach_the_goal_on_hand_built_scenes():
    scenes = [two_rooms_loose_key(), two_rooms_boxed_key(), three_rooms(), four_rooms_two_locked_doors(), four_rooms_boxed_key()]
    layouts = batch((scenes * 2)[:E])
    logs, _ = run_hierarchical(oracle(), SymbolicPlanner(), verify, PARAMS, layouts, jax.random.key(0))
    plans = [log.plans[0].steps for log in logs[: len(scenes)]]
    assert plans[1] == ("toggle grey box", "pick up grey key", "toggle grey door", "go to goal")
    assert plans[3] == ("pick up green key", "toggle green door", "pick up blue key", "toggle blue door", "go to goal")
    for log, state in zip(logs, (scenes * 2)[:E]):
        assert log.success and log.end == "goal" and log.attribution is None, log
        assert len(log.plans) == 1 and log.plans[0].valid_true
        outcomes = [o.outcome for o in log.subtasks]
        assert outcomes == ["done"] * (len(log.plans[0].steps) - 1) + ["goal"]
        assert log.reward == pytest.approx(1 - 0.9 * log.steps / PARAMS.max_steps)
        *_, (final, _, _) = replay(state, log, PARAMS)  # the logged actions reproduce the episode
        x, y = (int(v) for v in final.agent_pos)
        assert int(final.step_count) == log.steps and int(final.grid[x, y, 0]) == GOAL


@pytest.mark.slow
def test_replan_sees_the_current_scene_and_a_garbage_planner_is_an_invalid_plan():
    start = two_rooms_loose_key()
    after_pickup = dataclasses.replace(scene_from_state(start), carrying="red key")
    after_pickup = dataclasses.replace(after_pickup, objects={**after_pickup.objects, "right": ()})
    script = {
        canonical_text(jaxgrid.describe(start)): "1. pick up red key",  # invalid (it stops short of the goal), so a replan follows
        canonical_text(scene_text(after_pickup)): "1. toggle red door\n2. go to goal",
        canonical_text(jaxgrid.describe(three_rooms())): "Sure! The robot should open every door and then go. **Good luck**",
    }
    planner = CountingPlanner(ScriptedPlanner(script))
    layouts = batch([start, three_rooms()] * (E // 2))
    logs, _ = run_hierarchical(oracle(), planner, verify, PARAMS, layouts, jax.random.key(0), LoopConfig(max_replans=1))

    replanned = logs[0]
    assert replanned.success and [p.steps for p in replanned.plans] == [("pick up red key",), ("toggle red door", "go to goal")]
    assert not replanned.plans[0].valid_true and replanned.plans[1].valid_true  # the held key is only in the true scene
    assert [(o.plan, o.subtask, o.outcome) for o in replanned.subtasks] == [
        (0, "pick up red key", "done"), (1, "toggle red door", "done"), (1, "go to goal", "goal")
    ]  # fmt: skip

    garbage = logs[1]
    assert garbage.reward == 0 and garbage.steps == 0 and garbage.end == "plan_exhausted"
    assert len(garbage.plans) == 2 and all(p.steps is None and p.path == "scripted" for p in garbage.plans)
    assert garbage.attribution == INVALID_PLAN and "numbered" in garbage.plans[0].error


def two_rooms_box_without_the_key():
    """The grey door's key is nowhere in sight, so by the generator's rule it is in the grey box; this box
    holds a ball instead (contents the scene text cannot show)."""
    return build_state(
        n_rooms=2, doors=[Door(("left", "right"), "grey", locked=True)], door_cells=[(5, 4)],
        objects=[("goal", (2, 2)), ("grey box", (8, 2), "ball"), ("red key", (7, 8))],
        agent=((7, 2), 0), mission="go to goal",
    )  # fmt: skip


@pytest.mark.slow
def test_a_plan_valid_on_the_text_but_not_on_the_true_scene_is_the_planners_fault():
    """The symbolic planner trusts the rule; the true box breaks it. The oracle executor carries out
    what it can and the episode fails, and the blame is the plan's, not the executor's."""
    wrong, right = two_rooms_box_without_the_key(), two_rooms_boxed_key()
    logs, _ = run_hierarchical(oracle(), SymbolicPlanner(), verify, PARAMS, batch([wrong, right] * (E // 2)),
                               jax.random.key(0), LoopConfig(max_replans=1))  # fmt: skip
    for log in logs[0::2]:
        first = log.plans[0]
        assert first.steps == ("toggle grey box", "pick up grey key", "toggle grey door", "go to goal")
        assert first.valid and not first.valid_true and not log.success
        assert (log.attribution, log.failed_subtask, log.failed_kind) == (WRONG_PLAN, None, None)
    assert all(log.success and log.attribution is None for log in logs[1::2])  # the same plan where the rule holds


class BrokenPlanner:
    name = "broken"

    def plan(self, text):
        raise RuntimeError("the model server went away")


def test_a_planner_that_raises_fails_its_episodes_without_crashing_the_run():
    layouts = batch([two_rooms_loose_key()] * E)
    logs, timing = run_hierarchical(oracle(), BrokenPlanner(), verify, PARAMS, layouts, jax.random.key(0))
    assert timing.planner_calls == 3 * E and timing.segments == 0
    for log in logs:
        assert log.attribution == INVALID_PLAN and log.reward == 0 and log.steps == 0
        assert log.plans[0].path == "failed" and "RuntimeError: the model server went away" in log.plans[0].error


@pytest.mark.slow
def test_end_to_end_mode_is_the_training_semantics_of_evaluate():
    """planner=None plays the mission alone; a `done` ends the episode unpaid, as in train/evaluate.py."""
    layouts = ev.eval_layouts(PARAMS, ev.eval_keys("complex", E))
    table = np.array(jax.random.randint(jax.random.key(3), (E, PARAMS.max_steps), 0, jaxgrid.NUM_ACTIONS))
    table[:, :8] = np.where(table[:, :8] == DONE, LEFT, table[:, :8])
    logs, _ = run_hierarchical(Executor("scripted", scripted_policy, jnp.asarray(table)), None, verify, PARAMS, layouts,
                               jax.random.key(0))  # fmt: skip
    reference = ev.run_episodes(scripted_policy, jnp.asarray(table), PARAMS, layouts, jax.random.key(0))
    assert [log.steps for log in logs] == reference["length"].tolist()
    np.testing.assert_allclose([log.reward for log in logs], reference["reward"])
    assert all(not log.plans and log.subtasks[0].subtask == "go to goal" for log in logs)
    assert all(log.attribution in (EXECUTOR, TIMEOUT_FAIL) for log in logs if not log.success)
    probe = jnp.full((E, PARAMS.max_steps), STACK_PROBE, jnp.int32)  # `done` (the episode's end) once the stack is full
    for frames in (4, 8):
        played = ev.run_episodes(scripted_policy, probe, PARAMS, layouts, jax.random.key(0), frames)
        assert played["length"].tolist() == [frames] * E


# --- the benchmark script -----------------------------------------------------------------------


def test_rows_end_to_end_by_trained_task():
    """A checkpoint trained on the complex mission plays it alone, whatever its name; the others get every planner."""
    specs = [bench.PlannerSpec("symbolic"), bench.PlannerSpec("verified")]
    loaded = {"oracle": (object(), dict(checkpoint=None)), "all": (object(), dict(trained_task="all")),
              "mine": (object(), dict(trained_task="complex")), "complex": (None, "skipped: no checkpoint")}  # fmt: skip
    rows = bench.plan_rows(specs, loaded)
    alone = {row.executor: row.label for row in rows if row.planner is None}
    assert alone == {"mine": "mine end-to-end", "complex": "complex end-to-end"}
    assert sorted((row.executor, row.planner.mode) for row in rows if row.planner) == [
        ("all", "symbolic"), ("all", "verified"), ("oracle", "symbolic"), ("oracle", "verified")]


@pytest.mark.slow
def test_benchmark_end_to_end(tmp_path, capsys):
    planners = "symbolic"
    if importlib.util.find_spec("llama_cpp") is not None:
        from planner.models import ModelError, embedded_model_path

        try:
            embedded_model_path()
            planners = "symbolic,grammar,verified"
        except ModelError:
            pass
    missing = tmp_path / "no-such-checkpoint"
    out, rows_json = tmp_path / "out", tmp_path / "rows.json"
    rc = bench.main(["--episodes", str(E), "--planner", planners, "--executor", f"oracle,all={missing},complex={missing}",
                     "--out", str(out), "--json", str(rows_json), "--cache-dir", str(tmp_path / "cache")])  # fmt: skip
    printed = capsys.readouterr().out
    assert rc == 0
    assert "Table 10" in printed and "Table 11" in printed and "Failure attribution" in printed
    records = json.loads(rows_json.read_text())
    n_planners = len(planners.split(","))
    assert len(records) == 2 * n_planners + 1  # every planner x {oracle, all}, and complex end-to-end
    skipped = [r for r in records if r.get("skipped")]
    assert {r["executor"] for r in skipped} == {"all", "complex"} and all(str(missing) in r["reason"] for r in skipped)
    assert f"executor all: skipped: no checkpoint at {missing}" in printed
    ran = [r for r in records if not r.get("skipped")]
    assert {r["executor"] for r in ran} == {"oracle"} and len(ran) == n_planners
    for r in ran:
        assert r["episodes"] == E and 0 <= r["mean_reward_x100"] <= 100 and len(r["first10_rewards"]) == E
        assert r["mean_reward_x100_ci95"][0] <= r["mean_reward_x100"] <= r["mean_reward_x100_ci95"][1]
        assert r["exec_s"] > 0 and r["plan_s"] >= 0
        if r["planner_mode"] == "grammar":  # unchecked plans: the oracle carries out every valid one, so only those fail
            assert r["failed"] <= E - r["first_try_valid"] and r["success_rate"] == pytest.approx(1 - r["failed"] / E)
        else:  # symbolic and verified plans are valid: with the oracle executing them every episode succeeds
            assert r["success_rate"] == 1.0 and r["failed"] == 0 and 60 < r["mean_reward_x100"]
        if r["planner_mode"] != "symbolic":  # the defaults: the committed adapter, a grammar that only spells
            assert r["planner_adapter"] == PACKAGED_ADAPTER.name and r["grammar_steps"] == "present"
            assert 0 <= r["first_try_shortest"] <= r["first_try_valid"] <= E
    episodes = json.loads((out / "episodes.json").read_text())
    assert len(episodes) == E * n_planners and all(e["plans"] and e["subtasks"] for e in episodes)
    assert len((out / "episodes.csv").read_text().splitlines()) == E * n_planners + 1
    assert len(list((out / "gifs").glob("*/ep*_success.gif"))) == n_planners


@pytest.mark.slow
def test_benchmark_attribution_with_a_committed_executor_matches_its_episodes(tmp_path, capsys):
    """A real executor that fails some episodes: the row's failure counts are the episodes' verdicts, and the
    printed attribution table shows the same numbers."""
    rows_json, out = tmp_path / "rows.json", tmp_path / "out"
    assert bench.main(["--episodes", str(E), "--planner", "symbolic", "--executor", "distilled", "--out", str(out),
                       "--json", str(rows_json), "--no-gif", "--no-cache"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    (record,) = json.loads(rows_json.read_text())
    episodes = json.loads((out / "episodes.json").read_text())
    verdicts = [e["attribution"] for e in episodes if not e["success"]]
    assert record["failed"] == len(verdicts) > 0 and all(verdicts)
    assert record["failures"] == {cat: verdicts.count(cat) for cat in record["failures"]}
    executor_failures = [f"{e['failed_subtask']}:{e['failed_kind']}" for e in episodes if e["attribution"] == EXECUTOR]
    assert sum(record["executor_failures_by_subtask"].values()) == len(executor_failures)
    assert record["success_rate"] == pytest.approx(1 - len(verdicts) / E)
    f = record["failures"]
    row = next(line for line in printed.splitlines()[::-1] if line.startswith("symbolic + distilled"))
    assert row.split()[3:8] == [str(v) for v in (record["failed"], f["invalid_plan"], f["valid_but_wrong_plan"],
                                                  f["executor_failure"], f["timeout"])]  # fmt: skip


def test_first_try_counts_only_unrepaired_true_plans_and_shortest_by_the_symbolic_planner():
    text = scene_text(scene_from_state(two_rooms_loose_key()))
    shortest = SymbolicPlanner().plan(text).steps
    detour = ("go to the blue ball",) + tuple(shortest)

    def record(steps, path, valid_true=True):
        return PlanRecord(round=0, scene_text=text, steps=tuple(steps), path=path, latency_s=0.1, wall_s=0.1,
                          cached=False, valid=valid_true, valid_true=valid_true)  # fmt: skip

    plans = [record(shortest, "llm_first_try"), record(shortest, "llm_first_try"), record(detour, "llm_first_try"),
             record(shortest, "repaired"), record(shortest, "fallback"), record(("go to goal",), "llm_first_try", False)]
    llm = bench.first_try_counts(plans, bench.PlannerSpec("verified"))
    assert llm == dict(first_try_valid=3, first_try_shortest=2, first_try_shortest_rate=2 / 6)
    assert set(bench.first_try_counts(plans, bench.PlannerSpec("symbolic")).values()) == {None}
    assert set(bench.first_try_counts(plans, None).values()) == {None}


def test_benchmark_rejects_unknown_names(capsys):
    assert bench.main(["--planner", "gpt5"]) == 2
    assert bench.main(["--executor", "oracle=some/path"]) == 2
    assert "unknown planner 'gpt5'" in capsys.readouterr().err
    assert bench.main(["--executor", "mine"]) == 2 and "unknown executor 'mine'" in capsys.readouterr().err
    assert bench.parse_executors("plan_tuned,mine=runs/x,oracle") == dict(plan_tuned="checkpoints/plan_tuned",
                                                                          mine="runs/x", oracle=None)  # fmt: skip
