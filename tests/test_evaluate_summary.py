"""train/evaluate.py's summary rows: intervals, and failures split into timeouts and early ends."""

import numpy as np
import pytest

import jaxgrid
from train.evaluate import format_table, summarize


def _result():
    goal, pickup = jaxgrid.mission_id("go to goal"), jaxgrid.mission_id("pick up red key")
    # goto_goal: a win, a timeout, a win; pickup: an early end (a wrong done at step 7), a timeout, a win at the last step
    return dict(reward=[0.9, 0.0, 0.5, 0.0, 0.0, 0.1], length=[12, 121, 60, 7, 121, 121],
                mission_id=[goal, goal, goal, pickup, pickup, pickup])  # fmt: skip


def test_failures_split_into_timeouts_and_early_ends():
    rows = {r["subtask"]: r for r in summarize(_result(), max_steps=121)}
    assert set(rows) == {"goto_goal", "pickup", "overall"}
    assert rows["goto_goal"]["success_pct"] == pytest.approx(200 / 3)
    assert rows["goto_goal"]["timeout_pct"] == pytest.approx(100 / 3) and rows["goto_goal"]["ended_early_pct"] == 0
    # a win on the last step is a win, not a timeout
    assert rows["pickup"]["timeout_pct"] == pytest.approx(100 / 3)
    assert rows["pickup"]["ended_early_pct"] == pytest.approx(100 / 3)
    overall = rows["overall"]
    assert overall["episodes"] == 6 and overall["timeout_pct"] == pytest.approx(100 / 3)
    assert overall["success_pct"] + overall["timeout_pct"] + overall["ended_early_pct"] == pytest.approx(100)
    table = format_table(list(rows.values()), "header")
    assert "timeout %" in table and "ended early %" in table
    goal_line = next(line for line in table.splitlines() if line.startswith("goto_goal"))
    assert goal_line.split()[-2:] == ["33.3", "0.0"]  # its timeouts and early ends


def test_without_max_steps_there_is_no_split():
    rows = summarize(_result())
    assert all("timeout_pct" not in r for r in rows)
    assert "timeout" not in format_table(rows, "header")
    reward = np.array(_result()["reward"])
    assert rows[-1]["reward_x100"] == pytest.approx(100 * reward.mean())
    assert rows[-1]["reward_ci"][0] <= rows[-1]["reward_x100"] <= rows[-1]["reward_ci"][1]
