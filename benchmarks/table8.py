"""The paper's Tables 7-9 for the committed executors: every model on every subtask type.

    python benchmarks/table8.py                      # print the table (1000 episodes a cell)
    python benchmarks/table8.py --write-docs         # ... and write it into docs/RESULTS.md and checkpoints/README.md
    python benchmarks/table8.py --models moe --update    # re-run some models, keep the other published cells
    python benchmarks/table8.py --episodes 200 --json out/table8.json

Each cell is `train/evaluate.py`'s greedy evaluation of one checkpoint on one task's fixed
eval episodes (the same layouts for every model and for the oracle), so any cell can be
reproduced with `python train/evaluate.py checkpoints/NAME --task TASK`. The oracle row is
the breadth-first-search expert on the same episodes: the ceiling. Models whose checkpoint
is not committed are left out with a note. Numbers are mean reward x 100 (paper: "%").
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # `python benchmarks/table8.py`
    sys.path.insert(0, str(ROOT))

from benchmarks.records import write_json  # noqa: E402
from train import checkpoint as ckpt  # noqa: E402
from train.evaluate import EVAL_SEED, evaluate  # noqa: E402

CHECKPOINTS = ROOT / "checkpoints"
SUBTASK_TASKS = ("goto_goal", "goto_object", "pickup", "toggle")
COLUMNS = SUBTASK_TASKS + ("all",)

# name -> (label, the task it is scored on in checkpoints/README.md, the paper's numbers per column)
# Paper: Table 8 (experts and All, 1000 episodes; the ALL column from the original README),
# Table 7 (pickup / toggle from scratch), Table 9 (distillation, mixed subtasks). The paper's go-to
# experts were trained from scratch ("no gain from fine-tuning"); their numbers stand beside ours either way.
MODELS = {
    "goto_goal": ("Go to goal", "goto_goal", dict(goto_goal=86, goto_object=0, pickup=0, toggle=0, all=19)),
    "goto_object": ("Go to object", "goto_object", dict(goto_goal=0, goto_object=72, pickup=0, toggle=0, all=17)),
    "goto_goal_ft": ("Go to goal (ft from All)", "goto_goal", dict(goto_goal=86, goto_object=0, pickup=0, toggle=0, all=19)),
    "goto_object_ft": ("Go to object (ft from All)", "goto_object", dict(goto_goal=0, goto_object=72, pickup=0, toggle=0, all=17)),
    "pickup": ("Pick up (scratch)", "pickup", dict(pickup=57, all=26)),
    "pickup_ft": ("Pick up (ft from All)", "pickup", dict(goto_goal=0, goto_object=0, pickup=68, toggle=0, all=32)),
    "toggle": ("Toggle (scratch)", "toggle", dict(toggle=47, all=27)),
    "toggle_ft": ("Toggle (ft from All)", "toggle", dict(goto_goal=0, goto_object=0, pickup=0, toggle=65, all=47)),
    "all": ("All", "all", dict(goto_goal=75, goto_object=65, pickup=59, toggle=58, all=65)),
    "distilled_scratch": ("Distilled (random init)", "all", dict(goto_goal=86, goto_object=64, pickup=47, toggle=37, all=56)),
    "distilled": ("Distilled (from All)", "all", dict(all=67)),
    "moe": ("Mixture of experts (gate + 4 frozen experts)", "all", dict(all=72)),  # the original's README (SPEC Part B 5.4)
    "plan_tuned": ("Distilled + PPO on complex hand-overs (ours)", "all", {}),
    "plan_tuned_f16": ("plan_tuned widened to 16 frames + PPO on hand-overs (ours)", "all", {}),
    "generalist_f8": ("Distilled widened to 8 frames + PPO on subtasks and hand-overs (ours)", "all", {}),
    "generalist_f16": ("Distilled widened to 16 frames + PPO on subtasks and hand-overs (ours)", "all", {}),
    "unpooled_f16": ("No first-layer pool, 16 frames: oracle imitation + PPO on subtasks and hand-overs (ours)", "all", {}),
    "unpooled_f16_pickup2x": ("unpooled_f16 + 8M PPO steps, pickup worlds drawn twice as often (ours)", "all", {}),
    "unpooled_f16_core128": ("unpooled_f16_pickup2x + a recurrent core (GRU 128 over time), 6M PPO steps (ours)", "all", {}),
    "unpooled_f16_core128_target": ("unpooled_f16_core128 + a target channel, 13.9M PPO steps, hand-overs with their frames "
                                    "(ours)", "all", {}),
    # end to end: trained on the complex mission itself, scored on it alone (the paper's "No LM" row of Table 10)
    "complex": ("End-to-end PPO on complex missions (ft from All)", "complex", dict(complex=43)),
    "complex_unpooled_f16": ("unpooled_f16's recipe on complex missions, end to end (ours)", "complex", {}),
}
RESULTS = ROOT / "docs" / "RESULTS.md"
RESULTS_MARKERS = ("<!-- table8:start -->", "<!-- table8:end -->")
RECORDS = ROOT / "docs" / "data" / "table8.json"  # every published cell, so --update re-runs only some models
CKPT_MARKERS = ("<!-- checkpoints:start -->", "<!-- checkpoints:end -->")


def overall(rows: list[dict]) -> dict:
    """The row that scores the whole evaluation: "overall" for a mix, else the single subtask."""
    return next((r for r in rows if r["subtask"] == "overall"), rows[0])


def scored_tasks(name: str) -> tuple[str, ...]:
    """The tasks a model is evaluated on: the complex mission alone for an end-to-end model, else every column."""
    return ("complex",) if MODELS.get(name, (None, None))[1] == "complex" else COLUMNS


def evaluate_cell(policy: str, task: str, episodes: int, checkpoint=None) -> dict:
    report = evaluate(policy, task, episodes, checkpoint)
    row = overall(report["rows"])
    return dict(
        task=task, episodes=episodes,
        mean_reward_x100=round(row["reward_x100"], 2), reward_ci_x100=[round(x, 2) for x in row["reward_ci"]],
        success_pct=round(row["success_pct"], 2), success_ci_pct=[round(x, 2) for x in row["success_ci"]],
        mean_length_steps=round(row["mean_length"], 2),
    )  # fmt: skip


def merge_records(kept: list[dict], new: list[dict]) -> list[dict]:
    """`kept` cells with `new` ones added: the oracle first, then models in `MODELS` order (end to end last)."""
    order = ["oracle", *MODELS]
    merged = kept + new
    return sorted(merged, key=lambda r: order.index(r["model"]) if r["model"] in order else len(order))


def run(names: list[str], episodes: int, log=print, oracle: bool = True) -> tuple[list[dict], list[str]]:
    """One record per (model, task) cell, the oracle first (unless `oracle=False`); and the names that were skipped."""
    records, skipped = [], []
    for task in COLUMNS + ("complex",) if oracle else ():
        t0 = time.perf_counter()
        records.append(dict(model="oracle", label="Oracle (BFS, ceiling)", **evaluate_cell("oracle", task, episodes)))
        log(f"oracle on {task}: {records[-1]['mean_reward_x100']:.1f} ({time.perf_counter() - t0:.0f} s)")
    for name in names:
        path = CHECKPOINTS / name
        try:
            restored = ckpt.load(path)
        except ckpt.CheckpointError as e:
            log(f"skipped {name}: {e}")
            skipped.append(name)
            continue
        label, _, paper = MODELS.get(name, (name, None, {}))
        tasks = scored_tasks(name)
        for task in tasks:
            t0 = time.perf_counter()
            cell = evaluate_cell("model", task, episodes, path)
            paper_value = paper.get(task)
            records.append(
                dict(model=name, label=label, paper_reward_x100=paper_value,
                     trained_env_steps=int(restored.meta["env_steps"]), **cell)  # fmt: skip
            )
            log(f"{name} on {task}: {cell['mean_reward_x100']:.1f} ({time.perf_counter() - t0:.0f} s)")
    return records, skipped


def _cell(records, model, task) -> dict | None:
    return next((r for r in records if r["model"] == model and r["task"] == task), None)


def table8_markdown(records: list[dict], episodes: int) -> str:
    """Rows = models, columns = subtask types: ours (paper)."""
    head = "| model | " + " | ".join(c if c != "all" else "all (mix)" for c in COLUMNS) + " |"
    lines = [head, "|---" * (len(COLUMNS) + 1) + "|"]
    models = ["oracle"] + [m for m in MODELS if _cell(records, m, COLUMNS[0])]
    for m in models:
        cells = []
        for task in COLUMNS:
            r = _cell(records, m, task)
            paper = r.get("paper_reward_x100") if r else None
            text = "" if r is None else f"{r['mean_reward_x100']:.1f}"
            cells.append(text + (f" ({paper})" if paper is not None else ""))
        label = _cell(records, m, COLUMNS[0])["label"]
        lines.append(f"| {'**' + label + '**' if m == 'oracle' else label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\nMean reward x 100 over {episodes} fixed eval episodes per cell, greedy policy; the paper's number in brackets."


def checkpoints_markdown(records: list[dict], episodes: int) -> str:
    """One row per committed model: how it was made and its score on its own task next to the paper and the ceiling."""
    lines = [
        "| checkpoint | command | env steps | wall time | task | reward x100 [95% CI] | success % [95% CI] | paper | oracle |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in [m for m in MODELS if _cell(records, m, scored_tasks(m)[0])]:
        restored = ckpt.load(CHECKPOINTS / name)
        task = MODELS[name][1]
        r, o = _cell(records, name, task), _cell(records, "oracle", task)
        command = restored.meta.get("command", "(not recorded)")
        wall = restored.meta.get("total_wall_s", restored.meta.get("wall_s"))
        paper = r["paper_reward_x100"]
        lines.append(
            f"| `{name}` | `{command}` | {restored.meta.get('total_env_steps', r['trained_env_steps']):,} | "
            f"{'' if wall is None else f'{wall / 60:.0f} min'} | {task} | "
            f"{r['mean_reward_x100']:.1f} [{r['reward_ci_x100'][0]:.1f}, {r['reward_ci_x100'][1]:.1f}] | "
            f"{r['success_pct']:.1f} [{r['success_ci_pct'][0]:.1f}, {r['success_ci_pct'][1]:.1f}] | "
            f"{'' if paper is None else paper} | {o['mean_reward_x100']:.1f} |"
        )
    return "\n".join(lines) + f"\n\n`train/evaluate.py` over {episodes} episodes (eval seed {EVAL_SEED}), greedy."


def replace_between(path: Path, markers: tuple[str, str], body: str):
    text = path.read_text()
    pattern = re.compile(re.escape(markers[0]) + ".*?" + re.escape(markers[1]), re.S)
    if not pattern.search(text):
        raise ValueError(f"{path} has no {markers[0]} ... {markers[1]} section to replace")
    path.write_text(pattern.sub(lambda _: f"{markers[0]}\n{body}\n{markers[1]}", text))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/table8.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--models", default=",".join(MODELS), help="comma list of checkpoints/ names")
    p.add_argument("--json", default=None, metavar="PATH", help="write one record per (model, task) cell")
    p.add_argument("--write-docs", "--write-readme", dest="write_docs", action="store_true",
                   help="replace the tables in docs/RESULTS.md and checkpoints/README.md and their records in "
                        "docs/data/table8.json (--write-readme: the old name)")
    p.add_argument("--update", action="store_true",
                   help="with --write-docs implied: re-run only --models and keep every other published cell "
                        "(oracle included) from docs/data/table8.json")
    args = p.parse_args(argv)
    args.write_docs = args.write_docs or args.update
    names = [n for n in args.models.split(",") if n]
    unknown = [n for n in names if n not in MODELS]
    if unknown:
        p.error(f"unknown model(s) {', '.join(unknown)}; choose from {', '.join(MODELS)}")
    if args.write_docs and args.episodes != 1000:
        p.error("--write-docs publishes 1000-episode numbers only")
    kept = []
    if args.update:
        if not RECORDS.exists():
            p.error(f"--update needs {RECORDS.relative_to(ROOT)} from a full --write-docs run")
        kept = [r for r in json.loads(RECORDS.read_text()) if r["model"] not in names]
    records, skipped = run(names, args.episodes, log=lambda s: print(s, file=sys.stderr),
                           oracle=not any(r["model"] == "oracle" for r in kept))  # fmt: skip
    records = merge_records(kept, records)
    table = table8_markdown(records, args.episodes)
    print(table)
    if skipped:
        print(f"\nnot committed (skipped): {', '.join(skipped)}")
    if args.json:
        write_json(args.json, records)
    if args.write_docs:
        replace_between(RESULTS, RESULTS_MARKERS, table)
        replace_between(CHECKPOINTS / "README.md", CKPT_MARKERS, checkpoints_markdown(records, args.episodes))
        RECORDS.parent.mkdir(parents=True, exist_ok=True)
        RECORDS.write_text(json.dumps(records, indent=1) + "\n")
        print("wrote docs/RESULTS.md, checkpoints/README.md and docs/data/table8.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
