"""The layout generator at a git ref (the baseline) against the working tree's: compile time and layouts per second
of `jax.vmap(generate)`, side by side in one process.

    python benchmarks/generator_ab.py --baseline HEAD~1                 # task all and complex, 5 rounds
    XLA_FLAGS=--xla_backend_optimization_level=0 python benchmarks/generator_ab.py --baseline HEAD~1  # tests' level

Every trainer, eval loop and test compiles the generator (in the layout pool's refresh and in the eval layouts), so
its compile time is a share of the test suite's time, and its run time a share of PPO's pool refresh. Each round
compiles both versions afresh, alternating, then times `--calls` batches of `--layouts` layouts each; the table gives
medians over `--rounds` and the ratio to the baseline (docs/PERFORMANCE.md). The two versions must draw the same
layouts (checked on every batch), so a speed-up is never bought with a different world.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/generator_ab.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.ppo_ab import load_at  # noqa: E402
from benchmarks.records import report  # noqa: E402
from jaxgrid import generator as current  # noqa: E402
from jaxgrid.params import params_for_task  # noqa: E402


def _compile(module, params, layouts: int):
    # a new function each call, so it is compiled afresh
    batched = jax.jit(lambda keys: jax.vmap(lambda k: module.generate(k, params))(keys))
    keys = jax.random.split(jax.random.key(0), layouts)
    t0 = time.perf_counter()
    compiled = batched.lower(keys).compile()
    return compiled, time.perf_counter() - t0


def _run(compiled, layouts: int, calls: int, seed: int):
    """(seconds per batch, the last batch's grids)."""
    times = []
    for i in range(calls):
        keys = jax.random.split(jax.random.key(seed + i), layouts)
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(keys))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), np.asarray(state.grid)


def compare(baseline_ref: str, tasks=("all", "complex"), rounds=5, layouts=1024, calls=10) -> list[dict]:
    """One record per (task, version), baseline first: median compile seconds and layouts/s, ratios to the baseline."""
    versions = {baseline_ref: load_at(baseline_ref, ("jaxgrid/generator.py",)), "working tree": current}
    records = []
    for task in tasks:
        params = params_for_task(task)
        compile_s = {name: [] for name in versions}
        batch_s = {name: [] for name in versions}
        for r in range(rounds):  # alternating, so the machine's drift hits both alike
            grids = {}
            for name, module in versions.items():
                compiled, seconds = _compile(module, params, layouts)
                compile_s[name].append(seconds)
                seconds, grids[name] = _run(compiled, layouts, calls, seed=100 * r)
                batch_s[name].append(seconds)
            if not np.array_equal(*grids.values()):
                raise SystemExit(f"the two versions drew different layouts for task {task}: not comparable")
        rows = [dict(task=task, version=name, rounds=rounds, layouts=layouts, calls=calls,
                     compile_s=statistics.median(compile_s[name]),
                     layouts_per_s=layouts / statistics.median(batch_s[name])) for name in versions]  # fmt: skip
        for rec in rows:  # the baseline first
            rec["compile_x_baseline"] = rec["compile_s"] / rows[0]["compile_s"]
            rec["speed_x_baseline"] = rec["layouts_per_s"] / rows[0]["layouts_per_s"]
        records += rows
    return records


def print_table(records: list[dict]) -> None:
    r0 = records[0]
    print(f"jax.vmap(generate) over {r0['layouts']} layouts, median of {r0['rounds']} alternating rounds "
          f"({r0['calls']} timed batches each); the same layouts drawn by both")
    head = f"{'task':9s} {'version':24s} {'compile s':>9s} {'x baseline':>10s} {'layouts/s':>10s} {'x baseline':>10s}"
    print(head + "\n" + "-" * len(head))
    for r in records:
        print(f"{r['task']:9s} {r['version']:24s} {r['compile_s']:9.2f} {r['compile_x_baseline']:10.2f} "
              f"{r['layouts_per_s']:10,.0f} {r['speed_x_baseline']:10.2f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", required=True, help="git ref whose jaxgrid/generator.py is the baseline, e.g. HEAD~1")
    p.add_argument("--tasks", default="all,complex", help="comma list of tasks whose worlds are generated")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--layouts", type=int, default=1024, help="layouts per batch")
    p.add_argument("--calls", type=int, default=10, help="timed batches per round")
    p.add_argument("--json", metavar="PATH", help="also write the records as JSON")
    args = p.parse_args(argv)
    for name in ("rounds", "layouts", "calls"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1")
    try:
        records = compare(args.baseline, tuple(args.tasks.split(",")), args.rounds, args.layouts, args.calls)
    except ValueError as e:  # an unknown task or git ref
        print(f"error: {e}", file=sys.stderr)
        return 2
    return report(records, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
