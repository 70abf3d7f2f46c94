"""The committed checkpoints reproduce the numbers checkpoints/README.md reports for them.

benchmarks/table8.py writes that table from `train/evaluate.py`; re-running the evaluation
on the same fixed eval episodes must give the reported mean within `TOLERANCE_X100` (it is greedy
and deterministic, so it normally matches to the digit; the tolerance is a regression threshold that
leaves room for a different CPU's float rounding flipping a few argmaxes, far below the 95% interval's
half-width of about 2 points)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from train import evaluate as ev

ROOT = Path(__file__).resolve().parent.parent
ROW = re.compile(
    r"^\| `(?P<name>\w+)` \|.*\| (?P<task>\w+) \| (?P<mean>[\d.]+) \[(?P<lo>[\d.]+), (?P<hi>[\d.]+)\] \|", re.M
)
EPISODES = re.compile(r"`train/evaluate.py` over (\d+) episodes")
# the cheapest rows to re-run in CI (short episodes); the rest are reproduced by benchmarks/table8.py
CHECKED = ("goto_goal_ft", "all")
TOLERANCE_X100 = 0.5  # reward x 100: a regression threshold, not a confidence interval


def readme_rows() -> dict[str, dict]:
    text = (ROOT / "checkpoints" / "README.md").read_text()
    return {m["name"]: m.groupdict() for m in ROW.finditer(text)}


def test_readme_reports_every_committed_checkpoint():
    rows = readme_rows()
    committed = sorted(p.name for p in (ROOT / "checkpoints").iterdir() if (p / "ckpt").is_dir())
    assert committed, "no checkpoints committed under checkpoints/"
    assert sorted(rows) == committed


@pytest.mark.slow
@pytest.mark.parametrize("name", CHECKED)
def test_evaluate_reproduces_the_readme_number(name):
    rows = readme_rows()
    if name not in rows:
        pytest.fail(f"checkpoints/README.md has no row for {name}")
    episodes = int(EPISODES.search((ROOT / "checkpoints" / "README.md").read_text()).group(1))
    row = rows[name]
    report = ev.evaluate("model", row["task"], episodes, ROOT / "checkpoints" / name)
    got = next((r for r in report["rows"] if r["subtask"] == "overall"), report["rows"][0])
    assert abs(got["reward_x100"] - float(row["mean"])) <= TOLERANCE_X100, (got["reward_x100"], row)
    assert [round(v, 1) for v in got["reward_ci"]] == pytest.approx([float(row["lo"]), float(row["hi"])], abs=TOLERANCE_X100)


@pytest.mark.parametrize("doc", ["docs/RESULTS.md", "checkpoints/README.md"])
def test_table8_write_docs_rewrites_only_between_its_markers(doc, tmp_path):
    """`benchmarks/table8.py --write-docs` targets: each holds its markers, and only the text between them changes."""
    from benchmarks import table8

    markers = {"docs/RESULTS.md": table8.RESULTS_MARKERS, "checkpoints/README.md": table8.CKPT_MARKERS}[doc]
    assert {"docs/RESULTS.md": table8.RESULTS, "checkpoints/README.md": table8.CHECKPOINTS / "README.md"}[doc] == ROOT / doc
    text = (ROOT / doc).read_text()
    copy = tmp_path / "doc.md"
    copy.write_text(text)
    table8.replace_between(copy, markers, "NEW TABLE")
    new = copy.read_text()
    assert f"{markers[0]}\nNEW TABLE\n{markers[1]}" in new
    assert new.split(markers[0])[0] == text.split(markers[0])[0] and new.split(markers[1])[1] == text.split(markers[1])[1]
