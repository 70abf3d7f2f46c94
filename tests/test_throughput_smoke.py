"""Smoke test of benchmarks/throughput.py and its suites: the jaxgrid measurement on a tiny config, and --json output."""

import dataclasses
import json
import sys

import pytest

from benchmarks import throughput
from benchmarks.throughput_suites import base, envs, sb3, training


@pytest.mark.slow
def test_throughput_smoke(tmp_path, monkeypatch):
    result = envs.measure_jaxgrid(8, 10, 1, pool_size=16)
    row = base.record("jaxgrid", "jaxgrid auto_reset_step", "see-through", 8, **result)
    row = throughput.add_ratios([row])[0]
    for field in ("suite", "env", "view", "n_envs", "steps_per_s", "compile_s", "median_repeat_s", "scan_steps",
                  "repeats", "episodes_per_step", "status", "ratio_vs_navix_doorkey8x8", "ratio_vs_minigrid"):
        assert field in row, field
    assert row["status"] == "ok" and row["steps_per_s"] > 0 and row["compile_s"] > 0
    assert row["scan_steps"] == 10 and row["repeats"] == 1 and 0 <= row["episodes_per_step"] <= 1
    assert "jaxgrid auto_reset_step" in throughput.format_table([row])

    # The CLI end to end on the cheapest suite (python minigrid, or its "skipped" rows).
    path = tmp_path / "throughput.json"
    rows = throughput.main(["--smoke", "--only", "minigrid", "--json", str(path)])
    written = json.loads(path.read_text())
    assert written["mode"] == "smoke" and written["jax_version"]
    assert len(written["records"]) == len(rows) == 2
    for rec in written["records"]:
        assert rec["suite"] == "minigrid" and "steps_per_s" in rec
        # a measured row (minigrid is in the `dev` extra) or a skip for want of it, never an error
        assert (rec["status"] == "ok" and rec["steps_per_s"] > 0) or (rec["status"] == base.SKIPPED and rec["steps_per_s"] is None), rec

    # A missing optional package gives "skipped" rows, not a crash.
    monkeypatch.setitem(sys.modules, "navix", None)  # makes `import navix` raise ImportError
    skipped = throughput.add_ratios(envs.navix_suite(base.SMOKE))
    assert skipped and all(r["status"] == base.SKIPPED and r["steps_per_s"] is None for r in skipped)
    assert base.SKIPPED in throughput.format_table(skipped)


@pytest.mark.slow
def test_ppo_training_rows():
    """The rows' code paths, not their speed (compiling PPO dominates): tests/tiny_nets.py's network, a 1-room world."""
    pytest.importorskip("optax")  # the `train` extra
    from tiny_nets import TINY_NET

    result = training.measure_ppo(8, 4, 1, task="goto_goal", room_counts=(1,), num_epochs=1, num_minibatches=1,
                                    pool_size=16, network=TINY_NET)
    rows = [base.record("ppo", "ours", training.PPO_VIEW, 8, **result)]
    assert rows[0]["steps_per_s"] > 0 and rows[0]["compile_s"] > 0
    assert result["samples_per_update"] == 32 and 0 < result["rollout_frac"] < 1
    assert all(result[k] > 0 for k in ("rollout_s", "learn_s", "refresh_s"))

    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError:  # the `sb3` extra: its rows are skipped with a note, never an error
        skipped = sb3.sb3_suite(base.SMOKE)
        assert skipped and all(r["status"] == base.SKIPPED for r in skipped)
    else:
        baseline = sb3.measure_sb3(2, 16, 1, 1, gru="distinct")
        assert baseline["steps_per_s"] > 0 and baseline["samples_per_update"] == 32
        assert baseline["rollout_s"] > 0 and baseline["learn_s"] > 0
        rows.append(base.record("sb3", "sb3", sb3.SB3_VIEW, 2, **baseline))
    throughput.add_ratios(rows)
    assert rows[0]["ratio_vs_navix_doorkey8x8"] is None  # env ratios are for env rows only
    if len(rows) == 2:
        assert rows[0]["ratio_vs_sb3"] == pytest.approx(rows[0]["steps_per_s"] / rows[1]["steps_per_s"])
        assert "x SB3" in throughput.training_summary(rows)
    assert "ours" in throughput.format_training_table(rows)


@pytest.mark.slow
def test_population_training_rows():
    pytest.importorskip("optax")  # the `train` extra
    from tiny_nets import TINY_NET

    result = training.measure_population(2, 8, 4, 1, task="goto_goal", room_counts=(1,), num_epochs=1,
                                           num_minibatches=1, pool_size=16, network=TINY_NET)
    assert result["samples_per_update"] == 2 * 32 and result["population"] == 2
    assert result["steps_per_s"] == pytest.approx(64 / result["median_repeat_s"])
    row = throughput.add_ratios([base.record("pbt", "ours: jax PBT, 2 agents", training.PPO_VIEW, 8, **result)])
    assert "2 agents" in throughput.format_training_table(row)


def test_sb3_skipped_without_torch(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    rows = sb3.sb3_suite(base.SMOKE)
    assert rows and all(r["status"] == base.SKIPPED and r["steps_per_s"] is None for r in rows)
    assert "skipped" in capsys.readouterr().err
    assert base.SKIPPED in throughput.format_training_table(throughput.add_ratios(rows))


def test_ppo_rows_are_the_main_task_at_every_env_count_and_the_extra_tasks_at_the_first():
    cfg = dataclasses.replace(
        base.FULL, ppo_task="all", ppo_envs=(1024, 4096), ppo_extra_tasks=("goto_goal", "toggle")
    )
    assert training._ppo_runs(cfg) == [("all", 1024), ("all", 4096), ("goto_goal", 1024), ("toggle", 1024)]
    assert training._ppo_runs(dataclasses.replace(cfg, ppo_extra_tasks=())) == [("all", 1024), ("all", 4096)]


def test_ppo_suite_rows_name_their_task(monkeypatch):
    pytest.importorskip("optax")  # the `train` extra

    def fake_measure(n_envs, num_steps, updates, *, task, **kwargs):
        return dict(task=task, steps_per_s=1.0, samples_per_update=n_envs * num_steps)

    monkeypatch.setattr(training, "measure_ppo", fake_measure)
    cfg = dataclasses.replace(base.SMOKE, ppo_devices=1, ppo_extra_tasks=("goto_goal",))
    rows = training.ppo_suite(cfg)
    assert [(r["task"], r["n_envs"], r["status"]) for r in rows] == [("all", 8, "ok"), ("goto_goal", 8, "ok")]
    assert rows[1]["env"].startswith("ours: jax PPO, task goto_goal")


def test_sb3_suite_has_a_row_on_our_task_and_the_summary_names_each_env(monkeypatch):
    def fake_measure(n_envs, n_steps, updates, repeats, *, gru, env_id, **kwargs):
        return dict(steps_per_s=100.0 if env_id == sb3.SB3_ENV else 400.0, scan_steps=n_steps, gru=gru, sb3_env=env_id)

    monkeypatch.setattr(sb3, "measure_sb3", fake_measure)
    rows = sb3.sb3_suite(dataclasses.replace(base.SMOKE, ppo_task="all"))
    assert [r["sb3_env"] for r in rows] == [sb3.SB3_ENV, "JaxGrid-All-v0"]
    assert rows[1]["env"] == "SB3 PPO, torch, GRU per distinct mission (JaxGrid-All-v0)"
    assert rows[1]["view"] == sb3.SB3_JAXGRID_VIEW and all(len(r["env"]) <= 62 for r in rows)  # the table's column
    ours = base.record("ppo", "ours", training.PPO_VIEW, 8, steps_per_s=2000.0, scan_steps=4)
    summary = throughput.training_summary(throughput.add_ratios([ours, *rows]))
    assert "20.0x SB3 with the GRU per distinct mission on MiniGrid-KeyCorridorS4R3-v0" in summary
    assert "5.0x SB3 with the GRU per distinct mission on JaxGrid-All-v0 (through jaxgrid's Gymnasium adapter)" in summary
    off = sb3.sb3_suite(dataclasses.replace(base.SMOKE, sb3_on_jaxgrid=False))
    assert [r["sb3_env"] for r in off] == [sb3.SB3_ENV]


@pytest.mark.slow
def test_sb3_measures_our_task_through_the_adapter():
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("gymnasium")
    result = sb3.measure_sb3(2, 16, 1, 1, env_id="JaxGrid-GoToGoal-R1-v0")
    assert result["steps_per_s"] > 0 and result["samples_per_update"] == 32 and result["sb3_env"] == "JaxGrid-GoToGoal-R1-v0"
    assert result["rollout_s"] > 0 and result["learn_s"] > 0


@pytest.mark.slow
def test_xminigrid_rows_measure_both_views_or_skip(monkeypatch):
    """XLand-MiniGrid's DoorKey-8x8, see-through and occluded (the `bench` extra), never an error row; without
    the package, "skipped" rows."""
    rows = envs.xminigrid_suite(base.SMOKE)
    assert [(r["env"], r["view"]) for r in rows] == [(envs.XMINIGRID_LABEL, envs.XMINIGRID_VIEWS[o]) for o in (False, True)]
    for r in rows:
        assert (r["status"] == "ok" and r["steps_per_s"] > 0 and 0 <= r["episodes_per_step"] <= 1) or r["status"] == base.SKIPPED, r
    monkeypatch.setitem(sys.modules, "xminigrid", None)
    assert all(r["status"] == base.SKIPPED for r in envs.xminigrid_suite(base.SMOKE))
