"""Smoke test of benchmarks/throughput.py: the jaxgrid measurement on a tiny config, and --json output."""

import dataclasses
import importlib.util
import json
import pathlib
import sys

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "throughput.py"


@pytest.fixture(scope="module")
def throughput():
    # benchmarks/ is a folder of scripts, not a package: load the script by path.
    spec = importlib.util.spec_from_file_location("throughput", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the script runs
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def test_throughput_smoke(throughput, tmp_path, monkeypatch):
    result = throughput.measure_jaxgrid(8, 10, 1, pool_size=16)
    row = throughput.record("jaxgrid", "jaxgrid auto_reset_step", "see-through", 8, **result)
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
        assert rec["status"] != "ok" or rec["steps_per_s"] > 0

    # A missing optional package gives "skipped" rows, not a crash.
    monkeypatch.setitem(sys.modules, "navix", None)  # makes `import navix` raise ImportError
    skipped = throughput.add_ratios(throughput.navix_suite(throughput.SMOKE))
    assert skipped and all(r["status"] == throughput.SKIPPED and r["steps_per_s"] is None for r in skipped)
    assert throughput.SKIPPED in throughput.format_table(skipped)


# A tiny network and a 1-room world: the rows' code paths, not their speed (compiling PPO dominates).
TINY_NET = dict(conv_features=(4, 4, 4), direction_features=4, embed_dim=4, gru_features=8, hidden=(16,))


def test_ppo_training_rows(throughput):
    pytest.importorskip("optax")  # the `train` extra
    from train.network import NetworkConfig

    result = throughput.measure_ppo(8, 4, 1, task="goto_goal", room_counts=(1,), num_epochs=1, num_minibatches=1,
                                    pool_size=16, network=NetworkConfig(**TINY_NET))
    rows = [throughput.record("ppo", "ours", throughput.PPO_VIEW, 8, **result)]
    assert rows[0]["steps_per_s"] > 0 and rows[0]["compile_s"] > 0
    assert result["samples_per_update"] == 32 and 0 < result["rollout_frac"] < 1
    assert all(result[k] > 0 for k in ("rollout_s", "learn_s", "refresh_s"))

    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError:  # the `sb3` extra: its rows are skipped with a note, never an error
        skipped = throughput.sb3_suite(throughput.SMOKE)
        assert skipped and all(r["status"] == throughput.SKIPPED for r in skipped)
    else:
        sb3 = throughput.measure_sb3(2, 16, 1, 1, gru="distinct")
        assert sb3["steps_per_s"] > 0 and sb3["samples_per_update"] == 32
        assert sb3["rollout_s"] > 0 and sb3["learn_s"] > 0
        rows.append(throughput.record("sb3", "sb3", throughput.SB3_VIEW, 2, **sb3))
    throughput.add_ratios(rows)
    assert rows[0]["ratio_vs_navix_doorkey8x8"] is None  # env ratios are for env rows only
    if len(rows) == 2:
        assert rows[0]["ratio_vs_sb3"] == pytest.approx(rows[0]["steps_per_s"] / rows[1]["steps_per_s"])
        assert "x SB3" in throughput.training_summary(rows)
    assert "ours" in throughput.format_training_table(rows)


def test_population_training_rows(throughput):
    pytest.importorskip("optax")  # the `train` extra
    from train.network import NetworkConfig

    result = throughput.measure_population(2, 8, 4, 1, task="goto_goal", room_counts=(1,), num_epochs=1,
                                           num_minibatches=1, pool_size=16, network=NetworkConfig(**TINY_NET))
    assert result["samples_per_update"] == 2 * 32 and result["population"] == 2
    assert result["steps_per_s"] == pytest.approx(64 / result["median_repeat_s"])
    row = throughput.add_ratios([throughput.record("pbt", "ours: jax PBT, 2 agents", throughput.PPO_VIEW, 8, **result)])
    assert "2 agents" in throughput.format_training_table(row)


def test_sb3_skipped_without_torch(throughput, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    rows = throughput.sb3_suite(throughput.SMOKE)
    assert rows and all(r["status"] == throughput.SKIPPED and r["steps_per_s"] is None for r in rows)
    assert "skipped" in capsys.readouterr().err
    assert throughput.SKIPPED in throughput.format_training_table(throughput.add_ratios(rows))


def test_ppo_rows_are_the_main_task_at_every_env_count_and_the_extra_tasks_at_the_first(throughput):
    cfg = dataclasses.replace(
        throughput.FULL, ppo_task="all", ppo_envs=(1024, 4096), ppo_extra_tasks=("goto_goal", "toggle")
    )
    assert throughput._ppo_runs(cfg) == [("all", 1024), ("all", 4096), ("goto_goal", 1024), ("toggle", 1024)]
    assert throughput._ppo_runs(dataclasses.replace(cfg, ppo_extra_tasks=())) == [("all", 1024), ("all", 4096)]


def test_ppo_suite_rows_name_their_task(throughput, monkeypatch):
    pytest.importorskip("optax")  # the `train` extra

    def fake_measure(n_envs, num_steps, updates, *, task, **kwargs):
        return dict(task=task, steps_per_s=1.0, samples_per_update=n_envs * num_steps)

    monkeypatch.setattr(throughput, "measure_ppo", fake_measure)
    cfg = dataclasses.replace(throughput.SMOKE, ppo_devices=1, ppo_extra_tasks=("goto_goal",))
    rows = throughput.ppo_suite(cfg)
    assert [(r["task"], r["n_envs"], r["status"]) for r in rows] == [("all", 8, "ok"), ("goto_goal", 8, "ok")]
    assert rows[1]["env"].startswith("ours: jax PPO, task goto_goal")
