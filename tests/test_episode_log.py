"""`attribute` (train/episode_log.py): every category, and which fault wins when an episode has several.

Episode logs are built by hand here (no env, no jit); the loop's own attributions on real scenes are in
tests/test_hierarchical.py.
"""

import json

import pytest

from train.episode_log import (
    ATTRIBUTIONS, EXECUTOR, INVALID_PLAN, TIMEOUT_FAIL, UNATTRIBUTED, WRONG_PLAN, EpisodeLog, PlanRecord,
    SubtaskOutcome, attribute,
)  # fmt: skip

PLAN = ("pick up red key", "toggle red door", "go to goal")
KINDS = {"pick up red key": "pickup", "toggle red door": "toggle", "go to goal": "goto_goal"}


def plan(round_=0, steps=PLAN, valid=True, valid_true=True):
    return PlanRecord(round=round_, scene_text="scene", steps=steps, path="scripted", latency_s=0.0, wall_s=0.0,
                      cached=False, valid=valid, valid_true=valid_true)  # fmt: skip


def outcomes(plan_index, *results):
    """SubtaskOutcomes of plan `plan_index`: its subtasks in order, the i-th ending in results[i]."""
    return [SubtaskOutcome(plan_index, i, PLAN[i], KINDS[PLAN[i]], r, step=10 * (i + 1)) for i, r in enumerate(results)]


def episode(plans, subtasks, reward=0.0):
    return EpisodeLog(episode=0, reward=reward, steps=40, end="timeout", plans=plans, subtasks=subtasks)


def test_a_successful_episode_has_no_attribution():
    assert attribute(episode([plan()], outcomes(0, "done", "done", "goal"), reward=0.7)) == (None, None, None)


@pytest.mark.parametrize(
    "plans, expected",
    [
        ([plan(steps=None, valid=False, valid_true=False)], INVALID_PLAN),  # the planner returned no plan
        ([plan(valid=False, valid_true=False)], INVALID_PLAN),  # a plan that fails the verifier
        ([plan(valid=True, valid_true=False)], WRONG_PLAN),  # passes on the text, not on the true scene
    ],
)
def test_a_plan_that_cannot_reach_the_goal_is_the_planners_fault(plans, expected):
    """Even when the executor then fails a subtask of it: the plan is checked first."""
    assert attribute(episode(plans, outcomes(0, "failed"))) == (expected, None, None)


def test_a_failed_done_on_a_valid_plan_is_the_executors_and_names_the_subtask():
    assert attribute(episode([plan()], outcomes(0, "done", "failed"))) == (EXECUTOR, 2, "toggle")


def test_the_budget_running_out_is_a_timeout_on_that_subtask():
    assert attribute(episode([plan()], outcomes(0, "done", "done", "timeout"))) == (TIMEOUT_FAIL, 3, "goto_goal")


def test_a_failure_with_no_fault_on_record_is_unattributed():
    """Every subtask done on a valid plan and still no reward: nothing to blame, and the table says so."""
    assert attribute(episode([plan()], outcomes(0, "done", "done", "done"))) == (UNATTRIBUTED, None, None)


def test_the_first_fault_in_episode_order_wins():
    # plan 0 valid, its executor fails subtask 1; a later replan is invalid: the executor's failure came first
    first_executor = episode([plan(0), plan(1, valid=False, valid_true=False)],
                             outcomes(0, "failed") + outcomes(1, "timeout"))  # fmt: skip
    assert attribute(first_executor) == (EXECUTOR, 1, "pickup")
    # plan 0 ran to its end without a fault, then the replan is wrong: the planner's
    later_wrong_plan = episode([plan(0), plan(1, valid=True, valid_true=False)], outcomes(0, "done", "done", "done"))
    assert attribute(later_wrong_plan) == (WRONG_PLAN, None, None)
    # subtask numbers count across plans: the replan's first subtask is the episode's fourth
    across = episode([plan(0), plan(1)], outcomes(0, "done", "done", "done") + outcomes(1, "failed"))
    assert attribute(across) == (EXECUTOR, 4, "pickup")


def test_planner_free_episodes_blame_only_the_executor():
    solo = [SubtaskOutcome(0, 0, "go to goal", "goto_goal", "timeout", step=121)]
    assert attribute(episode([], solo)) == (TIMEOUT_FAIL, 1, "goto_goal")
    solo[0].outcome = "failed"
    assert attribute(episode([], solo)) == (EXECUTOR, 1, "goto_goal")


def test_the_record_is_json_and_drops_the_per_step_arrays():
    log = episode([plan(steps=None, valid=False, valid_true=False)], outcomes(0, "failed"))
    log.actions, log.missions = [1, 2], [3, 4]
    log.attribution, log.failed_subtask, log.failed_kind = attribute(log)
    record = json.loads(json.dumps(log.record()))
    assert "actions" not in record and "missions" not in record and record["success"] is False
    assert record["attribution"] in ATTRIBUTIONS and record["plans"][0]["steps"] is None
