"""Paired A/B of our PPO update: the PPO modules at a git ref (the baseline) against the working tree's.

    python benchmarks/ppo_ab.py --baseline HEAD~1                  # task all, 16 alternating rounds
    python benchmarks/ppo_ab.py --baseline main --task goto_goal --reps 12 --json ab.json
    python benchmarks/ppo_ab.py --baseline HEAD~1 --also train/network.py   # the ref's network too

Why paired: this shared machine's speed drifts by up to 2x within an hour, so two benchmark
runs minutes apart cannot resolve a 5-10% change. Here both versions are compiled in one
process and their whole updates (rollout, learning epochs, pool refresh, timed by
train/ppo_timing.py as benchmarks/throughput.py times them) alternate, round after round; the
claim is the ratio of the medians. By default the ref's PPO modules (train/ppo.py, and at refs
after the split train/ppo_config.py, ppo_algorithm.py and ppo_update.py) come from the ref and
everything else they import (jaxgrid, train.network, ...) is the working tree's; `--also` names
more of the ref's modules, loaded first, which the ref's PPO modules then import instead
(`--files` gives the whole list by hand, ending with train/ppo.py).
On the CPU it runs sharded over 2 host devices, as training does (it re-executes itself with
XLA_FLAGS set, as throughput.py's PPO rows do).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if __package__ in (None, ""):  # `python benchmarks/ppo_ab.py`: make the repository root importable
    sys.path.insert(0, str(ROOT))

from benchmarks.records import report  # noqa: E402
from train.ppo_timing import compile_phases, median_phases, timed_update  # noqa: E402

CHILD_ENV = "JAXGRID_PPO_AB_CHILD"
# train/ppo.py was one module until the split; after it, these (in import order) make up PPO
PPO_MODULES = ("train/ppo_config.py", "train/ppo_algorithm.py", "train/ppo_update.py", "train/ppo.py")


def ref_files(ref: str, root: Path = ROOT) -> tuple[str, ...]:
    """The PPO modules that exist at git `ref`, in import order (just train/ppo.py before the split)."""
    exists = [subprocess.run(["git", "cat-file", "-e", f"{ref}:{path}"], cwd=root, capture_output=True).returncode == 0
              for path in PPO_MODULES]  # fmt: skip
    return tuple(path for path, ok in zip(PPO_MODULES, exists) if ok) or ("train/ppo.py",)


def load_at(ref: str, files=None, root: Path = ROOT):
    """The modules `files` (paths like train/ppo.py; default `ref_files(ref)`) as they were at git `ref`, each
    imported as a module of its own, in the order given: while one is executed, the ones before it stand in for
    their dotted names (train.network ...), so its imports see the ref's versions. Returns the last one (the ppo
    module)."""
    files = ref_files(ref, root) if files is None else files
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
    rollout, learn, runner = compile_phases(fns, runner)
    return fns, rollout, learn, runner


def compare(baseline_ref: str, *, task: str = "all", reps: int = 16, num_envs: int = 1024, num_steps: int = 16,
            num_devices: int = 2, seed: int = 0, files=None) -> list[dict]:
    """One record per version (baseline first): median phase times, env-steps/s, ratio to the baseline."""
    from train import ppo as current

    versions = {baseline_ref: load_at(baseline_ref, files), "working tree": current}
    states = {name: _prepare(mod, task, num_envs, num_steps, num_devices, seed) for name, mod in versions.items()}
    times: dict[str, list[dict]] = {name: [] for name in states}
    for _ in range(reps):
        for name, (fns, rollout, learn, runner) in states.items():  # alternating, so drift hits both alike
            runner, phases = timed_update(fns, rollout, learn, runner)
            states[name] = (fns, rollout, learn, runner)
            times[name].append(phases)
    records = []
    for name, samples in times.items():
        med = median_phases(samples)
        records.append(dict(version=name, task=task, envs=num_envs, steps=num_steps, devices=num_devices, reps=reps,
                            **med, steps_per_s=num_envs * num_steps / med["update_s"]))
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
    p.add_argument("--baseline", required=True, help="git ref whose PPO modules are the baseline, e.g. HEAD~1")
    p.add_argument("--also", nargs="+", default=[], metavar="PATH",
                   help="more of the ref's modules, loaded before its PPO modules (e.g. train/network.py)")
    p.add_argument("--files", nargs="+", default=None, metavar="PATH",
                   help="the ref's modules by hand, imported in this order; the last must be train/ppo.py "
                        "(default: --also, then the ref's PPO modules)")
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
    try:
        files = args.files or [*args.also, *ref_files(args.baseline)]
        if files[-1] != "train/ppo.py":
            raise ValueError(f"--files must end with train/ppo.py (the update under test), got {files[-1]}")
        records = compare(args.baseline, task=args.task, reps=args.reps, num_envs=args.envs, num_steps=args.steps,
                          num_devices=args.devices, files=tuple(files))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return report(records, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
