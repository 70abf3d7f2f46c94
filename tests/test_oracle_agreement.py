"""benchmarks/oracle_agreement.py: the target-in-view test on frames (jaxgrid.observation), the per-kind rows, the
CLI on the oracle itself and its errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import oracle_agreement as oa
from jaxgrid.constants import BALL, COLOUR_TO_IDX, GOAL, GREEN, KEY
from jaxgrid.missions import MISSION_KIND, mission_id
from jaxgrid.observation import target_in_frames


def test_target_in_frames_needs_type_and_colour_except_for_the_goal():
    frames = np.zeros((3, 1, 7, 7, 3), np.uint8)
    frames[0, 0, 2, 3] = (BALL, COLOUR_TO_IDX["red"], 0)  # the red ball
    frames[1, 0, 2, 3] = (BALL, COLOUR_TO_IDX["blue"], 0)  # a ball of another colour
    frames[2, 0, 6, 6] = (GOAL, GREEN, 0)
    ids = np.array([mission_id("go to red ball"), mission_id("go to red ball"), mission_id("go to goal")])
    assert np.asarray(target_in_frames(frames, ids))[:, 0].tolist() == [True, False, True]
    frames[0, 0, 2, 3, 0] = KEY  # a red key is not the red ball
    assert not bool(target_in_frames(frames, ids)[0, 0])


def test_agreement_rows_split_by_kind_and_view():
    ids = np.array([mission_id("go to red ball"), mission_id("go to goal")])
    active = np.array([[True, True], [True, True], [True, False]])
    in_view = np.array([[True, False], [False, False], [False, False]])
    seen = np.array([[True, False], [True, False], [True, False]])
    optimal = np.array([[True, True], [False, False], [True, False]])
    records = dict(active=active, in_view=in_view, seen=seen, optimal=optimal, oracle=optimal)
    rows = {r["subtask"]: r for r in oa.agreement_rows(np.array([0.5, 0.0]), records, ids)}
    assert set(rows) == {"goto_object", "goto_goal", "overall"} and MISSION_KIND[ids].tolist() == [0, 3]
    ball, goal, overall = rows["goto_object"], rows["goto_goal"], rows["overall"]
    assert ball["steps"] == 3 and ball["optimal_in_view_pct"] == 100.0 and ball["optimal_seen_not_in_view_pct"] == 50.0
    assert ball["optimal_never_seen_pct"] is None and ball["reward_x100"] == 50.0
    assert goal["steps"] == 2 and goal["optimal_never_seen_pct"] == 50.0 and goal["optimal_in_view_pct"] is None
    assert overall["steps"] == 5 and overall["optimal_pct"] == 60.0 and overall["in_view_pct"] == 20.0
    assert "shortest, in view %" in oa.format_rows(list(rows.values()), "header")


def test_bad_checkpoint_is_one_line_and_exit_2(tmp_path, capsys):
    assert oa.main([str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no checkpoint at") and len(err.splitlines()) == 1


@pytest.mark.slow  # compiles the episode loop
def test_the_oracle_itself_takes_a_shortest_action_at_every_step(tmp_path, capsys):
    out = tmp_path / "agree.json"
    assert oa.main(["oracle", "--task", "goto_object", "--episodes", "16", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["checkpoint"] == "oracle" and row["episodes"] == 16 and row["steps"] > 16
    assert row["oracle_action_pct"] == 100.0 and row["optimal_pct"] == 100.0
    assert "oracle on goto_object" in capsys.readouterr().out
