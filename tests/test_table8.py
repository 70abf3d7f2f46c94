"""benchmarks/table8.py: the tables it writes from its records, and --update's merge of published cells."""

from __future__ import annotations

import pytest

from benchmarks import table8


def cell(model, task, reward, label=None):
    return dict(model=model, label=label or model, task=task, episodes=1000, mean_reward_x100=reward,
                reward_ci_x100=[reward - 1, reward + 1], success_pct=reward, success_ci_pct=[reward - 1, reward + 1],
                mean_length_steps=20.0, paper_reward_x100=None, trained_env_steps=1)  # fmt: skip


def rows_of(model, base):
    return [cell(model, task, base + i) for i, task in enumerate(table8.COLUMNS)]


def test_merge_keeps_the_published_cells_and_orders_rows_like_models():
    kept = rows_of("oracle", 90) + rows_of("all", 70) + rows_of("distilled", 75)
    new = rows_of("moe", 76) + rows_of("all", 71)  # --models moe,all: their old cells are dropped from kept
    merged = table8.merge_records([r for r in kept if r["model"] != "all"], new)
    models = [r["model"] for r in merged]
    assert models == sorted(models, key=["oracle", *table8.MODELS].index)
    assert [r["mean_reward_x100"] for r in merged if r["model"] == "all"] == [71, 72, 73, 74, 75]
    table = table8.table8_markdown(merged, 1000)
    assert table.index("| moe |") > table.index("| distilled |")  # MODELS order: moe after distilled
    assert "| moe | 76.0 | 77.0 | 78.0 | 79.0 | 80.0 |" in table


def test_update_without_published_records_is_a_usage_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(table8, "RECORDS", tmp_path / "none.json")
    monkeypatch.setattr(table8, "ROOT", tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        table8.main(["--models", "moe", "--update"])
    assert exit_info.value.code == 2 and "--update needs" in capsys.readouterr().err


def test_unknown_model_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        table8.main(["--models", "nope"])
    assert exit_info.value.code == 2 and "unknown model(s) nope" in capsys.readouterr().err


def test_end_to_end_models_are_scored_on_complex_missions_alone():
    assert table8.scored_tasks("complex") == table8.scored_tasks("complex_unpooled_f16") == ("complex",)
    assert table8.scored_tasks("unpooled_f16") == table8.scored_tasks("all") == table8.COLUMNS
    merged = table8.merge_records(rows_of("oracle", 90), [cell("complex_unpooled_f16", "complex", 80)] + rows_of("all", 70))
    assert [r["model"] for r in merged][-1] == "complex_unpooled_f16"  # end-to-end rows after the subtask executors
    table = table8.table8_markdown(merged, 1000)
    assert "| all |" in table and "complex_unpooled_f16" not in table  # Table 8's columns are the subtasks
