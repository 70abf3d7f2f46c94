"""benchmarks/curves_vs_time.py: a recipe's stages are laid end to end on one clock, the table reads the curve
at each mark (nothing after a recipe ended), and bad recipes get a usage error."""

from __future__ import annotations

import csv
import json

from benchmarks import curves_vs_time as cvt


def _run(folder, rows):
    folder.mkdir()
    with open(folder / "curve.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["update", "env_steps", "wall_s", "mean_return"])
        for i, (wall, steps, ret) in enumerate(rows):
            w.writerow([i + 1, steps, wall, ret])
    return folder


def test_stages_are_joined_on_one_clock(tmp_path, capsys):
    a = _run(tmp_path / "a", [(60, 100, 0.1), (300, 500, 0.4)])
    b = _run(tmp_path / "b", [(120, 200, 0.7), (600, 1000, 0.8)])
    scratch = _run(tmp_path / "s", [(60, 100, 0.05), (900, 2000, 0.5)])
    out = tmp_path / "plot"
    assert cvt.main([f"two stages={a}+{b}", f"scratch={scratch}", "--out", str(out), "--every", "5",
                     "--json", str(tmp_path / "t.json")]) == 0  # fmt: skip
    rows = list(csv.DictReader(open(out.with_suffix(".csv"))))
    joined = [(float(r["wall_min"]), int(r["env_steps"]), float(r["mean_reward_x100"])) for r in rows if r["recipe"] == "two stages"]
    assert joined == [(1.0, 100, 10.0), (5.0, 500, 40.0), (7.0, 700, 70.0), (15.0, 1500, 80.0)]
    assert out.with_suffix(".png").stat().st_size > 0
    table = {(r["recipe"], r["wall_min"]): r["mean_reward_x100"] for r in json.loads((tmp_path / "t.json").read_text())}
    assert table["two stages", 5.0] == 40.0 and table["two stages", 10.0] == 70.0 and table["two stages", 15.0] == 80.0
    assert table["scratch", 10.0] == 5.0 and table["scratch", 15.0] == 50.0
    assert "two stages" in capsys.readouterr().out


def test_bad_recipes_are_usage_errors(tmp_path, capsys):
    assert cvt.main(["no label", "--out", str(tmp_path / "x")]) == cvt.EXIT_USAGE
    assert "LABEL=RUN" in capsys.readouterr().err
    assert cvt.main([f"x={tmp_path / 'missing'}", "--out", str(tmp_path / "x")]) == cvt.EXIT_USAGE
    assert "no curve.csv" in capsys.readouterr().err
