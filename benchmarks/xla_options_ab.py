"""XLA compiler options A/B on our programs: each program lowered once, compiled with XLA's defaults and with
`--options`, then called alternately, in one process.

    python benchmarks/xla_options_ab.py --options xla_cpu_use_fusion_emitters=false
    python benchmarks/xla_options_ab.py --options xla_cpu_use_fusion_emitters=false --level 0   # the tests' level
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/xla_options_ab.py ...  # sharded, as training

The programs are PPO's two phases (rollout and learning, `--task`, `--envs` x `--steps`, the default network) and the
layout generator (`jax.vmap(generate)` over `--layouts`). Each round lowers and compiles every program afresh with
both option sets, alternating, then times `--calls` calls of each; the table gives medians over `--rounds` and the
ratio of the options to the defaults. `--level N` sets `xla_backend_optimization_level` on both sides (the suite
compiles at 0). Both sides must compute the same thing: the largest difference between their outputs is in every record.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/xla_options_ab.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.records import report  # noqa: E402
from jaxgrid import generator  # noqa: E402
from jaxgrid.params import params_for_task  # noqa: E402


def parse_options(items) -> dict:
    """["name=value", ...] -> {name: bool | int | float | str}, as XLA's compile options take them."""
    options = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"an option is NAME=VALUE, got {item!r}")
        low = value.lower()
        if low in ("true", "false"):
            options[name] = low == "true"
        else:
            try:
                options[name] = int(value)
            except ValueError:
                try:
                    options[name] = float(value)
                except ValueError:
                    options[name] = value
    return options


def max_difference(a, b) -> float:
    """The largest absolute difference between two pytrees' numeric leaves, keys as their data (0.0 where equal)."""
    worst = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype.kind in "biuf" and x.size:
            worst = max(worst, float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))))
    return worst


def _fresh(fn, *args):
    """A factory of (lowered, args): `fn` traced and lowered anew on each call, so no compile cache can answer."""
    return lambda: (jax.jit(lambda *a: fn(*a)).lower(*args), args)


def ppo_programs(task: str, num_envs: int, num_steps: int, seed: int = 0) -> dict:
    """{name: factory} for PPO's rollout and learning phase on all local devices."""
    from train import ppo

    cfg = ppo.PPOConfig(task=task, num_envs=num_envs, num_steps=num_steps, seed=seed)
    fns = ppo.make_update(cfg, ppo.make_mesh(jax.device_count()))
    runner = fns.init_runner(jax.random.key(seed))
    runner = jax.device_put(runner, fns.shardings(runner))
    out = jax.block_until_ready(jax.jit(fns.rollout)(runner))
    return {"ppo rollout": _fresh(fns.rollout, runner), "ppo learn": _fresh(fns.learn, *out[:4])}


def generator_program(task: str, layouts: int) -> dict:
    params = params_for_task(task)
    keys = jax.random.split(jax.random.key(0), layouts)
    return {f"generator x{layouts}": _fresh(lambda k: jax.vmap(lambda one: generator.generate(one, params))(k), keys)}


def _time_calls(compiled, args, calls: int):
    """(median seconds per call, the last output)."""
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def compare(programs: dict, options: dict, level: int | None = None, rounds: int = 3, calls: int = 5) -> list[dict]:
    """One record per (program, side), defaults first: median compile and call seconds, ratios to the defaults.
    `programs`: {name: factory}, each call of a factory a new (lowered, args) to compile once."""
    base = {} if level is None else {"xla_backend_optimization_level": level}
    sides = {"defaults": base, "options": {**base, **options}}
    records = []
    for name, make in programs.items():
        compile_s = {side: [] for side in sides}
        call_s = {side: [] for side in sides}
        outputs = {}
        for _ in range(rounds):
            for side, opts in sides.items():  # alternating, so the machine's drift hits both alike
                lowered, args = make()
                t0 = time.perf_counter()
                compiled = lowered.compile(compiler_options=opts)
                compile_s[side].append(time.perf_counter() - t0)
                seconds, outputs[side] = _time_calls(compiled, args, calls)
                call_s[side].append(seconds)
        diff = max_difference(outputs["defaults"], outputs["options"])
        for side, opts in sides.items():
            c, s = statistics.median(compile_s[side]), statistics.median(call_s[side])
            records.append(dict(program=name, side=side, options=opts, rounds=rounds, calls=calls, compile_s=c,
                                call_s=s, max_abs_difference=diff))
        d = records[-2]
        for r in records[-2:]:
            r["x_defaults_compile"] = r["compile_s"] / d["compile_s"]
            r["x_defaults_call"] = r["call_s"] / d["call_s"]
    return records


def print_table(records: list[dict]) -> None:
    print(f"XLA options A/B on {jax.device_count()} {jax.devices()[0].platform} device(s), medians of "
          f"{records[0]['rounds']} alternating rounds; options: {records[-1]['options']}")
    head = f"{'program':20s} {'side':9s} {'compile s':>9s} {'call ms':>9s} {'x compile':>9s} {'x call':>7s} " \
           f"{'max |diff|':>10s}"  # fmt: skip
    print(head + "\n" + "-" * len(head))
    for r in records:
        print(f"{r['program']:20s} {r['side']:9s} {r['compile_s']:9.2f} {1e3 * r['call_s']:9.1f} "
              f"{r['x_defaults_compile']:9.2f} {r['x_defaults_call']:7.2f} {r['max_abs_difference']:10.2e}")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--options", nargs="+", required=True, metavar="NAME=VALUE",
                   help="XLA compile options against the defaults, e.g. xla_cpu_use_fusion_emitters=false")
    p.add_argument("--level", type=int, default=None,
                   help="xla_backend_optimization_level on both sides (default: XLA's; the tests use 0)")
    p.add_argument("--programs", default="ppo,generator", help="comma-separated: ppo, generator")
    p.add_argument("--task", default="all")
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--layouts", type=int, default=1024)
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds, each compiling both sides afresh")
    p.add_argument("--calls", type=int, default=5, help="timed calls per program, side and round")
    p.add_argument("--json", metavar="PATH", help="also write the records as JSON")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        options = parse_options(args.options)
        wanted = [w.strip() for w in args.programs.split(",") if w.strip()]
        unknown = set(wanted) - {"ppo", "generator"}
        if unknown or not wanted:
            raise ValueError(f"--programs takes ppo and/or generator, got {args.programs!r}")
        programs = {}
        if "ppo" in wanted:
            programs.update(ppo_programs(args.task, args.envs, args.steps))
        if "generator" in wanted:
            programs.update(generator_program(args.task, args.layouts))
        records = compare(programs, options, args.level, args.rounds, args.calls)
    except (ValueError, jax.errors.JaxRuntimeError) as err:
        print(f"error: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    return report(records, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
