"""What benchmarks/throughput.py measures (`BenchConfig`: FULL, QUICK, SMOKE), the table row
every suite returns (`record`) and the suite registry (`register`)."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable

# --- configuration -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """How much to measure. `steps_per_repeat` is the target number of env steps in one
    timed repeat; the scan length is that divided by the batch size, clipped to
    [min_scan, max_scan], so small batches still run long enough to time."""

    batch_sizes: tuple[int, ...] = (1, 64, 1024, 4096)
    steps_per_repeat: int = 1_000_000
    min_scan: int = 100
    max_scan: int = 2000
    repeats: int = 5
    pool_size: int = 1024
    python_steps: int = 5000  # per repeat, for the python minigrid loop
    python_repeats: int = 5
    seed: int = 0
    # secondary rows (the frame-stacked env, navix's second env) run at these sizes; None = batch_sizes
    secondary_batch_sizes: tuple[int, ...] | None = None
    navix_envs: tuple[str, ...] = ("Navix-DoorKey-8x8-v0", "Navix-KeyCorridorS3R3-v0")  # the first is the reference
    # PPO training (the ppo and sb3 suites): ours at these env counts x ppo_steps, timed over ppo_updates updates
    ppo_envs: tuple[int, ...] = (1024, 4096)
    ppo_steps: int = 16
    ppo_updates: int = 3
    ppo_task: str = "all"  # the main rows (every ppo_envs) and the SB3 ratio's numerator
    # one more row each at ppo_envs[0]: a one-mission task, where the mission GRU table is a single row
    ppo_extra_tasks: tuple[str, ...] = ("goto_goal",)
    ppo_pool_size: int = 4096
    # host devices for ours (a mesh, as `train` shards): None = one per CPU core, the way train/ppo.py is
    # run on a CPU (XLA_FLAGS=--xla_force_host_platform_device_count=2 on 2 cores).
    # More devices than this process has: the ppo suite runs in a child process with that XLA flag,
    # so the env rows keep one device.
    ppo_devices: int | None = None
    # population-based training (the pbt suite): P agents of pbt_envs envs x ppo_steps each, one vmapped update;
    # a population that divides over the devices is sharded over them, and pbt_single_device adds that P on one
    # device (the scaling ratio)
    pbt_populations: tuple[int, ...] = (1, 4, 16)
    pbt_envs: int = 256
    pbt_updates: int = 3
    pbt_single_device: int | None = 4
    # stable-baselines3: 16 envs x sb3_n_steps per update (the original: 1024), sb3_updates per timed repeat
    sb3_envs: int = 16
    sb3_n_steps: int = 1024
    sb3_updates: int = 1
    sb3_repeats: int = 3
    sb3_variants: tuple[str, ...] = ("distinct", "per-sample")  # how the torch network runs the mission GRU
    sb3_on_jaxgrid: bool = True  # one more row: the first variant on ppo_task through jaxgrid's Gymnasium adapter
    # torch intra-op threads; None = torch's default (one per core). One, as OpenMP's spinning threads
    # slow small batches on a shared machine (docs/PERFORMANCE.md, "Benchmark settings and why")
    sb3_torch_threads: int | None = 1

    def secondary_sizes(self) -> tuple[int, ...]:
        return self.batch_sizes if self.secondary_batch_sizes is None else self.secondary_batch_sizes

    def scan_length(self, n_envs: int) -> int:
        return int(min(self.max_scan, max(self.min_scan, self.steps_per_repeat // n_envs)))


FULL = BenchConfig()
QUICK = BenchConfig(batch_sizes=(1, 64, 4096), steps_per_repeat=100_000, min_scan=20, max_scan=500, repeats=3,
                    pool_size=512, python_steps=2000, python_repeats=3, secondary_batch_sizes=(4096,),
                    navix_envs=("Navix-DoorKey-8x8-v0",),  # compiles dominate a quick run: one navix env and
                    ppo_envs=(1024,), ppo_updates=2, ppo_pool_size=1024,  # one PPO env count (docs/PERFORMANCE.md)
                    pbt_envs=64, pbt_updates=2,
                    sb3_n_steps=128)  # the same 256-sample minibatches, shorter rollouts
SMOKE = BenchConfig(batch_sizes=(8,), steps_per_repeat=80, min_scan=10, max_scan=10, repeats=1, pool_size=16,
                    python_steps=20, python_repeats=1, ppo_envs=(8,), ppo_steps=4, ppo_updates=1, ppo_pool_size=16,
                    ppo_devices=1, pbt_populations=(1, 2), pbt_envs=8, pbt_updates=1, pbt_single_device=None,
                    sb3_envs=2, sb3_n_steps=16, sb3_updates=1, sb3_repeats=1, sb3_variants=("distinct",))

SKIPPED = "skipped (not installed)"
PPO_SUITES = ("ppo", "pbt", "sb3")  # training rows: their own table and ratio, not the env ratios


def record(suite: str, env: str, view: str, n_envs: int, **fields) -> dict:
    """One table row. Keys carry their units; `steps_per_s` is None for skipped rows."""
    row = dict(suite=suite, env=env, view=view, n_envs=n_envs, steps_per_s=None, best_steps_per_s=None, compile_s=None,
               median_repeat_s=None, scan_steps=None, repeats=None, episodes_per_step=None, status="ok")
    row.update(fields)
    return row


# --- suite registry ------------------------------------------------------------------

SUITES: dict[str, Callable[[BenchConfig], list[dict]]] = {}
DEFAULT_SUITES: list[str] = []  # what a plain run (and --quick) runs, in order


def register(name: str, default: bool = True):
    """Add a suite `fn(cfg) -> list of records`; `default=False` runs it only under --only."""
    def add(fn):
        if name in SUITES:
            raise ValueError(f"suite {name!r} registered twice")
        SUITES[name] = fn
        if default:
            DEFAULT_SUITES.append(name)
        return fn
    return add


def fmt(value, spec: str, missing: str = "-") -> str:
    """`value` formatted with `spec`, or `missing` for None (a skipped or failed measurement)."""
    return missing if value is None else format(value, spec)


def progress(row: dict) -> None:
    """One line on stderr as each row is measured, so a long run shows where it is."""
    sps = fmt(row["steps_per_s"], ",.0f", row["status"])
    print(f"  .. {row['env']} [{row['view']}] n={row['n_envs']}: {sps} steps/s", file=sys.stderr, flush=True)
