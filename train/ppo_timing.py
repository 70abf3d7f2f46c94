"""Phase-by-phase timing of one PPO update (rollout, learn, pool refresh), shared by
benchmarks/throughput.py and benchmarks/ppo_ab.py so both time the same thing.

`compile_phases` compiles the three phases for a runner and runs one untimed update;
`timed_update` runs one more update and returns the seconds of each phase. Works on any
object with train/ppo_update.py's `PPOFunctions` interface (`rollout`, `learn`,
`refresh_runner`), so ppo_ab can time a git ref's functions with it.
"""

from __future__ import annotations

import statistics
import time

import jax

PHASES = ("rollout_s", "learn_s", "refresh_s")


def compile_phases(fns, runner):
    """-> (rollout, learn, runner): the rollout and learning phase compiled for `runner`'s shapes
    and shardings, and the runner after one untimed warm-up update."""
    rollout = jax.jit(fns.rollout).lower(runner).compile()
    out = jax.block_until_ready(rollout(runner))
    learn = jax.jit(fns.learn).lower(*out[:4]).compile()
    runner = jax.block_until_ready(fns.refresh_runner(learn(*out[:4])[0]))
    return rollout, learn, runner


def timed_update(fns, rollout, learn, runner):
    """One update -> (runner, {phase: seconds}) for the phases in `PHASES`."""
    t0 = time.perf_counter()
    runner, traj, adv, ret, _ = jax.block_until_ready(rollout(runner))
    t1 = time.perf_counter()
    runner, _ = jax.block_until_ready(learn(runner, traj, adv, ret))
    t2 = time.perf_counter()
    runner = jax.block_until_ready(fns.refresh_runner(runner))
    return runner, dict(rollout_s=t1 - t0, learn_s=t2 - t1, refresh_s=time.perf_counter() - t2)


def median_phases(samples: list[dict]) -> dict:
    """{phase: median seconds} over the dicts `timed_update` returned, plus their sum `update_s`."""
    med = {p: statistics.median(s[p] for s in samples) for p in PHASES}
    return dict(med, update_s=sum(med.values()))
