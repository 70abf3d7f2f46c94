"""Paired A/B of our PPO update: train/ppo.py at a git ref (the baseline) against the working tree's.

    python benchmarks/ppo_ab.py --baseline HEAD~1                  # task all, 16 alternating rounds
    python benchmarks/ppo_ab.py --baseline main --task goto_goal --reps 12 --json ab.json

Why paired: this shared machine's speed drifts by up to 2x within an hour, so two benchmark
runs minutes apart cannot resolve a 5-10% change. Here both versions are compiled in one
process and their whole updates (rollout, learning epochs, pool refresh, timed as
benchmarks/throughput.py times them) alternate, round after round; the claim is the ratio
of the medians. By default only train/ppo.py comes from the ref and everything it imports
(jaxgrid, train.network, ...) is the working tree's; `--files` names more of the ref's modules
(e.g. `--files train/network.py train/ppo.py`), which the ref's ppo.py then imports instead.
On the CPU it runs sharded over 2 host devices, as training does (it re-executes itself with
XLA_FLAGS set, as throughput.py's PPO rows do).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHILD_ENV = "JAXGRID_PPO_AB_CHILD"
PHASES = ("rollout_s", "learn_s", "refresh_s")


def load_at(ref: str, files=("train/ppo.py",), root: Path = ROOT):
    """The modules `files` (paths like train/ppo.py) as they were at git `ref`, each imported as a module of its
    own, in the order given: while one is executed, the ones before it stand in for their dotted names
    (train.network ...), so its imports see the ref's versions. Returns the last one (the ppo module)."""
    module = None
    replaced = {}
    try:
        for path in files:
            proc = subprocess.run(["git", "show", f"{ref}:{path}"], cwd=root, capture_output=True, text=True)
            if proc.returncode != 0:
                raise ValueError(f"cannot read {path} at git ref {ref!r}: {proc.stderr.strip() or 'git failed'}")
            dotted = path.removesuffix(".py").replace("/", ".")
            name = f"{dotted.replace('.', '_')}_at_" + re.sub(r"\W", "_", ref)
            module = types.ModuleType(name)
            module.__file__ = f"{ref}:{path}"
            sys.modules[name] = module  # dataclasses look their module up while the class is built
            exec(compile(proc.stdout, module.__file__, "exec"), module.__dict__)
            replaced.setdefault(dotted, sys.modules.get(dotted))
            sys.modules[dotted] = module
    finally:
        for dotted, original in replaced.items():  # the working tree's modules again, for everyone else
            if original is None:
                sys.modules.pop(dotted, None)
            else:
                sys.modules[dotted] = original
    return module


def _prepare(ppo, task: str, num_envs: int, num_steps: int, num_devices: int, seed: int):
    """(fns, rollout, learn, runner): compiled and warmed up (one untimed update)."""
    import jax

    cfg = ppo.PPOConfig(task=task, num_envs=num_envs, num_steps=num_steps, seed=seed)
    fns = ppo.make_update(cfg, ppo.make_mesh(num_devices))
    runner = fns.init_runner(jax.random.key(seed))
    runner = jax.device_put(runner, fns.shardings(runner))
    rollout = jax.jit(fns.rollout).lower(runner).compile()
    out = jax.block_until_ready(rollout(runner))
    learn = jax.jit(fns.learn).lower(*out[:4]).compile()
    runner = jax.block_until_ready(fns.refresh_runner(learn(*out[:4])[0]))
    return fns, rollout, learn, runner


def _timed_update(fns, rollout, learn, runner):
    """One update -> (runner, the seconds of each phase)."""
    import jax

    t0 = time.perf_counter()
    runner, traj, adv, ret, _ = jax.block_until_ready(rollout(runner))
    t1 = time.perf_counter()
    runner, _ = jax.block_until_ready(learn(runner, traj, adv, ret))
    t2 = time.perf_counter()
    runner = jax.block_until_ready(fns.refresh_runner(runner))
    return runner, dict(rollout_s=t1 - t0, learn_s=t2 - t1, refresh_s=time.perf_counter() - t2)


def compare(baseline_ref: str, *, task: str = "all", reps: int = 16, num_envs: int = 1024, num_steps: int = 16,
            num_devices: int = 2, seed: int = 0, files=("train/ppo.py",)) -> list[dict]:
    """One record per version (baseline first): median phase times, env-steps/s, ratio to the baseline."""
    from train import ppo as current

    versions = {baseline_ref: load_at(baseline_ref, files), "working tree": current}
    states = {name: _prepare(mod, task, num_envs, num_steps, num_devices, seed) for name, mod in versions.items()}
    times = {name: {p: [] for p in PHASES} for name in states}
    for _ in range(reps):
        for name, (fns, rollout, learn, runner) in states.items():  # alternating, so drift hits both alike
            runner, phases = _timed_update(fns, rollout, learn, runner)
            states[name] = (fns, rollout, learn, runner)
            for phase, dt in phases.items():
                times[name][phase].append(dt)
    records = []
    for name, phases in times.items():
        med = {p: statistics.median(v) for p, v in phases.items()}
        update_s = sum(med.values())
        records.append(dict(version=name, task=task, envs=num_envs, steps=num_steps, devices=num_devices, reps=reps,
                            **med, update_s=update_s, steps_per_s=num_envs * num_steps / update_s))
    for r in records:
        r["x_baseline"] = records[0]["update_s"] / r["update_s"]
    return records


def print_table(records: list[dict]) -> None:
    print(f"paired PPO updates, task {records[0]['task']}, {records[0]['envs']} envs x {records[0]['steps']} steps, "
          f"{records[0]['devices']} devices, median of {records[0]['reps']} alternating rounds")
    cols = ("rollout s", 9), ("learn s", 8), ("refresh s", 9), ("env-steps/s", 12), ("x baseline", 10)
    head = f"{'version':24s} " + " ".join(f"{c:>{w}s}" for c, w in cols)
    print(head + "\n" + "-" * len(head))
    for r in records:
        print(f"{r['version']:24s} {r['rollout_s']:9.3f} {r['learn_s']:8.3f} {r['refresh_s']:9.3f} "
              f"{r['steps_per_s']:12,.0f} {r['x_baseline']:10.3f}")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", required=True, help="git ref whose train/ppo.py is the baseline, e.g. HEAD~1")
    p.add_argument("--files", nargs="+", default=["train/ppo.py"], metavar="PATH",
                   help="the ref's modules to use, imported in this order; the last must be train/ppo.py")
    p.add_argument("--task", default="all")
    p.add_argument("--reps", type=int, default=16, help="alternating rounds (each times one update per version)")
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--devices", type=int, default=2, help="mesh size (host devices on the CPU)")
    p.add_argument("--json", metavar="PATH", help="also write the records as JSON")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    flag = f"--xla_force_host_platform_device_count={args.devices}"
    if args.devices > 1 and flag not in os.environ.get("XLA_FLAGS", "") and not os.environ.get(CHILD_ENV):
        # the host device count is fixed when JAX starts: run again with it set
        env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flag).strip(), **{CHILD_ENV: "1"})
        return subprocess.call([sys.executable, __file__, *(sys.argv[1:] if argv is None else argv)], env=env)
    sys.path.insert(0, str(ROOT))
    try:
        if args.files[-1] != "train/ppo.py":
            raise ValueError(f"--files must end with train/ppo.py (the update under test), got {args.files[-1]}")
        records = compare(args.baseline, task=args.task, reps=args.reps, num_envs=args.envs, num_steps=args.steps,
                          num_devices=args.devices, files=tuple(args.files))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print_table(records)
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=2))
        print(f"wrote {len(records)} records to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
