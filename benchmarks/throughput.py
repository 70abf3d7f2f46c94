"""Env and PPO training throughput, side by side: jaxgrid vs navix vs the original python
`minigrid`, and our PPO vs stable-baselines3's on minigrid.

    python benchmarks/throughput.py            # full run (~20 minutes on 2 cores)
    python benchmarks/throughput.py --quick    # a few minutes; what CI runs after the tests
    python benchmarks/throughput.py --json out.json --only jaxgrid navix
    python benchmarks/throughput.py --quick --only ppo sb3   # the training rows alone

Every JAX measurement goes through one harness (`time_jax_scan`): a jitted `lax.scan` of K
steps over a vmapped batch, random actions drawn as one `randint` of shape (n,) per step
from a key carried in the scan, compiled ahead of time (timed separately as `compile_s`),
run once untimed, then timed R times with `block_until_ready`; the record holds the median.
The carry (env state, last observation, reward sum, finished-episode count) is returned, so
XLA cannot drop the env or its observation as dead code.

Extension point: a suite is a function `suite(cfg: BenchConfig) -> list[dict]` registered
with `@register("name")` in a module of benchmarks/throughput_suites/ (imported below); each
dict is one table row (see `record`). This file is the CLI, the ratios and the tables.

PPO training (suites `ppo` and `sb3`, their own table): ours is train/ppo.py's update, timed
phase by phase (rollout, learning epochs, pool refresh; `measure_ppo` with train/ppo_timing.py); the baseline is SB3's
`PPO.learn` with a torch copy of the executor network on the real minigrid (`measure_sb3`;
needs the `sb3` extra, else its rows are skipped with a note), and the same SB3 pipeline on our
task through jaxgrid's Gymnasium adapter. Both use SPEC B4's hyperparameters and 4 epochs; the
table's ratio is env-steps/s over the first SB3 row's, the summary line ours over each SB3 row's. On one
device by default; XLA_FLAGS=--xla_force_host_platform_device_count=2 runs ours sharded over
two, as train/ppo.py is run on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/throughput.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

# importing a suite module registers its suites; a plain run runs them in this order
from benchmarks.throughput_suites import envs, training, sb3  # noqa: E402  # isort: skip
from benchmarks.throughput_suites.base import DEFAULT_SUITES, FULL, PPO_SUITES, QUICK, SMOKE, SUITES, BenchConfig, fmt  # noqa: E402


# --- ratios, table, header -------------------------------------------------------------


def add_ratios(rows: list[dict]) -> list[dict]:
    """ratio_vs_navix_doorkey8x8: steps/s over navix DoorKey-8x8's at the same n_envs;
    ratio_vs_minigrid: over python minigrid DoorKey-8x8's (one env)."""
    navix_ref = {r["n_envs"]: r["steps_per_s"] for r in rows if r["env"] == envs.NAVIX_REFERENCE and r["steps_per_s"]}
    minigrid_ref = next((r["steps_per_s"] for r in rows if r["env"] == envs.MINIGRID_REFERENCE and r["steps_per_s"]), None)
    for r in rows:
        sps = r["steps_per_s"]
        nav = navix_ref.get(r["n_envs"])
        env_row = r["suite"] not in PPO_SUITES
        r["ratio_vs_navix_doorkey8x8"] = sps / nav if sps and nav and env_row else None
        r["ratio_vs_minigrid"] = sps / minigrid_ref if sps and minigrid_ref and env_row else None
    # training rows: env-steps/s over SB3's (the first SB3 row measured, the stronger variant)
    sb3_ref = next((r["steps_per_s"] for r in rows if r["suite"] == "sb3" and r["steps_per_s"]), None)
    for r in rows:
        if r["suite"] in PPO_SUITES:
            r["ratio_vs_sb3"] = r["steps_per_s"] / sb3_ref if r["steps_per_s"] and sb3_ref else None
    return rows


COLUMNS = (("env", 36), ("view", 26), ("n_envs", 6), ("steps/s", 12), ("x navix DK8", 11), ("x minigrid", 10),
           ("compile s", 9))


def format_row(r: dict) -> str:
    if r["status"] != "ok":
        cells = (r["env"], r["view"], str(r["n_envs"]), r["status"])
        return f"{cells[0]:<36} {cells[1]:<26} {cells[2]:>6} {cells[3]}"
    cells = (r["env"], r["view"], str(r["n_envs"]), fmt(r["steps_per_s"], ",.0f"),
             fmt(r["ratio_vs_navix_doorkey8x8"], ".2f"), fmt(r["ratio_vs_minigrid"], ",.0f"),
             fmt(r["compile_s"], ".1f"))
    return " ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, (_, w)) in enumerate(zip(cells, COLUMNS)))


def format_table(rows: list[dict]) -> str:
    head = " ".join(name.ljust(w) if i < 2 else name.rjust(w) for i, (name, w) in enumerate(COLUMNS))
    return "\n".join([head, "-" * len(head)] + [format_row(r) for r in rows])


TRAIN_COLUMNS = (("trainer", 62), ("envs x steps", 12), ("env-steps/s", 11), ("rollout s", 9), ("learn s", 8),
                 ("rollout %", 9), ("start-up s", 10), ("x sb3", 6))


def format_training_row(r: dict) -> str:
    shape = f"{r['n_envs']} x {r['scan_steps']}" if r.get("scan_steps") else str(r["n_envs"])
    if r["status"] != "ok":
        return f"{r['env']:<62} {shape:>12} {r['status']}"
    rollout_pct = None if r.get("rollout_frac") is None else 100 * r["rollout_frac"]
    cells = (r["env"], shape, fmt(r["steps_per_s"], ",.0f"), fmt(r.get("rollout_s"), ".2f"),
             fmt(r.get("learn_s"), ".2f"), fmt(rollout_pct, ".0f"), fmt(r["compile_s"], ".0f"),
             fmt(r.get("ratio_vs_sb3"), ".1f"))
    return " ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, (_, w)) in enumerate(zip(cells, TRAIN_COLUMNS)))


def format_training_table(rows: list[dict]) -> str:
    """PPO training rows: per-update times (median), the share of the rollout, env-steps/s over SB3's."""
    head = " ".join(n.ljust(w) if i == 0 else n.rjust(w) for i, (n, w) in enumerate(TRAIN_COLUMNS))
    return "\n".join([head, "-" * len(head)] + [format_training_row(r) for r in rows])


def training_summary(rows: list[dict]) -> str | None:
    """One line: ours (the first PPO row) over each SB3 row."""
    ours = next((r for r in rows if r["suite"] == "ppo" and r["steps_per_s"]), None)
    baselines = [r for r in rows if r["suite"] == "sb3" and r["steps_per_s"]]
    if ours is None or not baselines:
        return None
    parts = [f"{ours['steps_per_s'] / r['steps_per_s']:.1f}x SB3 with the {sb3.SB3_GRU.get(r.get('gru'), '?')} "
             f"on {_sb3_env_label(r.get('sb3_env', sb3.SB3_ENV))}" for r in baselines]
    return (f"PPO training env-steps/s, ours ({ours['n_envs']} envs x {ours['scan_steps']} steps) / SB3 "
            f"({baselines[0]['n_envs']} envs x {baselines[0]['scan_steps']} steps): " + "; ".join(parts))


def _sb3_env_label(env_id: str) -> str:
    return f"{env_id} (through jaxgrid's Gymnasium adapter)" if env_id.startswith("JaxGrid-") else env_id


def _version(module: str) -> str:
    try:
        from importlib.metadata import version
        return version(module)
    except Exception:
        return "not installed"


def _load_average() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def environment_info() -> dict:
    return dict(jax_version=jax.__version__, devices=[repr(d) for d in jax.devices()], python=platform.python_version(),
                machine=platform.machine(), cpu_count=os.cpu_count(), navix_version=_version("navix"),
                minigrid_version=_version("minigrid"), load_average_1min_start=_load_average())


# --- CLI -------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer steps and repeats, no 1024 batch (a few minutes)")
    p.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)  # tiny config for the test
    p.add_argument("--json", metavar="PATH", help="write one JSON record per row")
    p.add_argument("--only", nargs="+", choices=sorted(SUITES), help="run only these suites")
    p.add_argument("--batch-sizes", type=int, nargs="+", help="override the batch sizes")
    p.add_argument("--repeats", type=int, help="override the number of timed repeats")
    return p.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    cfg = SMOKE if args.smoke else QUICK if args.quick else FULL
    if args.batch_sizes:
        cfg = dataclasses.replace(cfg, batch_sizes=tuple(args.batch_sizes))
    if args.repeats:
        cfg = dataclasses.replace(cfg, repeats=args.repeats, python_repeats=args.repeats)
    return cfg


def main(argv=None) -> list[dict]:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--ppo-child"]:  # internal: a training suite on more host devices (`training.run_in_child`)
        return training.child_main(argv)
    args = parse_args(argv)
    cfg = config_from_args(args)
    info = environment_info()
    mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    print(f"env throughput ({mode}): jax {info['jax_version']} on {', '.join(info['devices'])}; "
          f"{info['cpu_count']} CPUs; navix {info['navix_version']}; minigrid {info['minigrid_version']}")
    print(f"median of {cfg.repeats} repeats of a jitted scan of ~{cfg.steps_per_repeat:,} env steps "
          f"(scan length {cfg.min_scan}-{cfg.max_scan}); random actions; auto-reset included; "
          f"jaxgrid pool {cfg.pool_size} layouts, generated before timing", flush=True)
    load = info["load_average_1min_start"]
    if load is not None and load > 0.5 * (os.cpu_count() or 1):
        print(f"warning: 1-min load average {load:.1f} on {os.cpu_count()} CPUs: other work shares the machine, "
              f"timings will be low and noisy", flush=True)
    t0 = time.perf_counter()
    names = args.only or DEFAULT_SUITES
    # the env table first, then the training suites (the slow ones): a run cut short still shows the env rows
    env_rows = [row for name in names if name not in PPO_SUITES for row in SUITES[name](cfg)]
    if env_rows:
        print(format_table(add_ratios(env_rows)), flush=True)
    train_rows = [row for name in names if name in PPO_SUITES for row in SUITES[name](cfg)]
    rows = add_ratios(env_rows + train_rows)
    if train_rows:
        print(("\n" if env_rows else "") + "PPO training (4 epochs; SB3: minibatches of 256, ours: 4 per epoch; "
              "times per update, median; start-up = compile or model build + first update, untimed):")
        print(format_training_table(train_rows))
        summary = training_summary(train_rows)
        if summary:
            print(summary)
    wall = time.perf_counter() - t0
    info["load_average_1min_end"] = _load_average()
    print(f"total {wall:.0f} s; 1-min load average at start {fmt(info['load_average_1min_start'], '.1f')}, "
          f"at end {fmt(info['load_average_1min_end'], '.1f')}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(info, mode=mode, config=dataclasses.asdict(cfg), wall_s=wall, records=rows), f, indent=1)
        print(f"wrote {len(rows)} records to {args.json}")
    return rows


if __name__ == "__main__":
    main()
