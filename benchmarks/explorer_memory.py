"""How much memory an executor needs: train/explorer.py's expert with a window of the last K views, on the
fixed eval episodes, beside the oracle on the full state.

    python benchmarks/explorer_memory.py                                  # K = 2, 4, 8, 16, every view
    python benchmarks/explorer_memory.py --tasks all --windows 4 8 --json out/memory.json

The executors see a frame stack of 4 views (jaxgrid/wrappers.py); an expert that plans on the cells of its
last K views, with the oracle's search, shows what a frame stack of K could reach if the network used it as
well. Window 0 remembers every view since the episode began. `complex` is end to end (no planner): the
goal mission of the 2-4 room world, the hardest test of memory. Mean reward x 100 and success with 95%
intervals (train/evaluate.py's `summarize`), greedy, 1000 episodes by default.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/explorer_memory.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

import jaxgrid  # noqa: E402
from benchmarks.records import write_json  # noqa: E402
from train.evaluate import EVAL_SEED, eval_keys, eval_layouts, run_episodes, summarize  # noqa: E402
from train.executors import oracle_policy  # noqa: E402
from train.explorer import explorer_policy  # noqa: E402

TASKS = ("goto_goal", "goto_object", "pickup", "toggle", "all", "complex")
WINDOWS = (2, 4, 8, 16, 0)


def measure(tasks, windows, episodes: int, log=print) -> list[dict]:
    """One record per (task, expert): the oracle, then the explorer for each window."""
    records = []
    for task in tasks:
        params = jaxgrid.params_for_task(task)
        layouts = eval_layouts(params, eval_keys(task, episodes))
        experts = [("oracle", None, oracle_policy)] + [
            (f"explorer, {'every view' if k == 0 else f'last {k} views'}", k, explorer_policy(k, params.see_through_walls))
            for k in windows
        ]
        for name, window, policy in experts:
            t0 = time.perf_counter()
            overall = summarize(run_episodes(policy, None, params, layouts, jax.random.key(EVAL_SEED)))[-1]
            records.append(dict(task=task, expert=name, window_views=window, episodes=episodes,
                                reward_x100=overall["reward_x100"], reward_ci_x100=overall["reward_ci"],
                                success_pct=overall["success_pct"], mean_length_steps=overall["mean_length"],
                                wall_s=time.perf_counter() - t0))  # fmt: skip
            log(f"{task} {name}: {overall['reward_x100']:.1f} ({records[-1]['wall_s']:.0f} s)")
    return records


def format_table(records: list[dict]) -> str:
    tasks = list(dict.fromkeys(r["task"] for r in records))
    experts = list(dict.fromkeys(r["expert"] for r in records))
    cell = {(r["task"], r["expert"]): r for r in records}
    lines = ["mean reward x100 (success %) on the eval episodes; complex: end to end",
             f"{'expert':<28}" + "".join(f"{t:>16}" for t in tasks)]  # fmt: skip
    for e in experts:
        lines.append(f"{e:<28}" + "".join(
            f"{cell[t, e]['reward_x100']:>9.1f} ({cell[t, e]['success_pct']:5.1f})" if (t, e) in cell else f"{'-':>16}"
            for t in tasks))  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/explorer_memory.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="default: all six")
    p.add_argument("--windows", nargs="+", type=int, default=list(WINDOWS),
                   help="views remembered, 0 = every view (default: 2 4 8 16 0)")  # fmt: skip
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--json", default=None, metavar="PATH", help="also write one record per (task, expert) here")
    args = p.parse_args(argv)
    if args.episodes < 1 or any(k < 0 for k in args.windows):
        p.error("--episodes must be >= 1 and every --windows value >= 0")
    records = measure(args.tasks, args.windows, args.episodes, log=lambda m: print(f"# {m}", flush=True))
    print(format_table(records))
    if args.json:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
