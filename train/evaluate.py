"""Evaluate a policy on fixed eval episodes: mean reward x 100 and success rate, per subtask type.

    python train/evaluate.py runs/goto_goal-s42 --task goto_goal --episodes 1000
    python train/evaluate.py --policy oracle --task toggle          # the ceiling
    python train/evaluate.py CKPT --task all --json out/all.json

Episodes: every episode starts from a fresh `jaxgrid.reset` with a key drawn from a fixed
eval seed (`EVAL_SEED`, folded with the task), never from a training pool, so every model
and the oracle see the same layouts for a task. The model acts greedily (argmax of its
logits). Intervals are 95%: the normal approximation (mean +- 1.96 s / sqrt(n)) for the
mean reward (clipped to [0, 100]), the Wilson score interval for the success rate.
The policies and checkpoint loading live in train/executors.py.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/evaluate.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train import checkpoint as ckpt
from train.cli import parse_rooms
from train.executors import POLICIES, builtin_policy, load_executor, stateful
from train.executors import Executor

EVAL_SEED = 20_260_921


def eval_keys(task: str, episodes: int, seed: int = EVAL_SEED) -> jax.Array:
    """The fixed episode keys of a task: the same layouts for every policy evaluated on it."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), jaxgrid.TASKS.index(task)), episodes)


# --- the episode loop ----------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _layouts_fn(env_params: jaxgrid.EnvParams):
    return jax.jit(jax.vmap(jaxgrid.reset, in_axes=(0, None)), static_argnums=1)


def eval_layouts(env_params: jaxgrid.EnvParams, keys: jax.Array):
    """(states, first obs) of the eval episodes: generated once, shared by every policy evaluated."""
    return _layouts_fn(env_params)(keys, env_params)


@functools.lru_cache(maxsize=None)
def _episodes_fn(policy, env_params: jaxgrid.EnvParams, frames: int):
    step = jax.vmap(jaxgrid.step, in_axes=(0, 0, 0, None))
    init_carry, act = stateful(policy)

    @jax.jit
    def run(policy_params, states, obs, key):
        stacked = jax.vmap(lambda o: W.stack_first(o, frames))(obs)
        n = states.step_count.shape[0]

        def cond(c):
            return (c[0] < env_params.max_steps) & jnp.any(c[3])

        def body(c):
            t, state, stacked, active, reward, length, key, carry = c
            key, k_act, k_env = jax.random.split(key, 3)
            action, carry = act(policy_params, state, stacked, k_act, carry)
            state, obs, r, terminated, truncated, _ = step(jax.random.split(k_env, n), state, action, env_params)
            stacked = jax.vmap(W.stack_push)(stacked, obs)
            reward = reward + jnp.where(active, r, 0.0)
            length = length + active.astype(jnp.int32)
            active = active & ~(terminated | truncated)
            return t + 1, state, stacked, active, reward, length, key, carry

        init = (0, states, stacked, jnp.ones(n, bool), jnp.zeros(n, jnp.float32), jnp.zeros(n, jnp.int32), key,
                init_carry(states))  # fmt: skip
        reward, length = jax.lax.while_loop(cond, body, init)[4:6]
        return dict(reward=reward, length=length, mission_id=states.mission_id)

    return run


def run_episodes(policy, policy_params, env_params: jaxgrid.EnvParams, layouts, key: jax.Array,
                 frames: int = W.N_FRAMES) -> dict:  # fmt: skip
    """Play each layout's episode to its end (or max_steps) with `policy` (a hashable function
    (policy_params, states, stacked obs, key) -> actions, or a stateful pair (init(states) -> carry,
    act(policy_params, states, stacked obs, key, carry) -> (actions, carry))) on a stack of `frames`.
    Returns (E,) NumPy arrays: reward, length, mission_id. Compiled once per (policy, env params, frames)."""
    states, obs = layouts
    return jax.device_get(_episodes_fn(policy, env_params, frames)(policy_params, states, obs, key))


# --- statistics ----------------------------------------------------------------------


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def summarize(result: dict, max_steps: int | None = None) -> list[dict]:
    """One row per subtask type present, then "overall" when there are several. With `max_steps`, each
    row also splits its failures into timeouts (the episode ran to `max_steps`) and early ends (a `done`
    that finished nothing, or a step onto the goal during another subtask): `timeout_pct`, `ended_early_pct`."""
    reward, length = np.asarray(result["reward"], np.float64), np.asarray(result["length"])
    kinds = MISSION_KIND[np.asarray(result["mission_id"])]
    groups = [(KIND_NAMES[k], kinds == k) for k in range(len(KIND_NAMES)) if np.any(kinds == k)]
    if len(groups) > 1:
        groups.append(("overall", np.ones_like(kinds, bool)))
    rows = []
    for name, mask in groups:
        r, n = reward[mask], int(mask.sum())
        half = 1.96 * r.std(ddof=1) / math.sqrt(n) if n > 1 else float("nan")
        wins = int((r > 0).sum())
        lo, hi = wilson(wins, n)
        rows.append(
            dict(
                subtask=name, episodes=n,
                reward_x100=100 * r.mean(), reward_ci=[max(0.0, 100 * (r.mean() - half)), min(100.0, 100 * (r.mean() + half))],
                success_pct=100 * wins / n, success_ci=[100 * lo, 100 * hi],
                mean_length=float(length[mask].mean()),
            )  # fmt: skip
        )
        if max_steps is not None:
            timeouts = int(((r <= 0) & (length[mask] >= max_steps)).sum())
            rows[-1].update(timeout_pct=100 * timeouts / n, ended_early_pct=100 * (n - wins - timeouts) / n)
    return rows


def format_table(rows: list[dict], header: str) -> str:
    split = all("timeout_pct" in r for r in rows)
    lines = [header, f"{'subtask':<12} {'episodes':>8}  {'reward x100 [95% CI]':<22} {'success % [95% CI]':<22} {'length':>6}"
                     + ("  timeout %  ended early %" if split else "")]  # fmt: skip
    for r in rows:
        rew = f"{r['reward_x100']:5.1f} [{r['reward_ci'][0]:5.1f}, {r['reward_ci'][1]:5.1f}]"
        suc = f"{r['success_pct']:5.1f} [{r['success_ci'][0]:5.1f}, {r['success_ci'][1]:5.1f}]"
        failures = f"  {r['timeout_pct']:9.1f}  {r['ended_early_pct']:13.1f}" if split else ""
        lines.append(f"{r['subtask']:<12} {r['episodes']:>8}  {rew:<22} {suc:<22} {r['mean_length']:6.1f}{failures}")
    return "\n".join(lines)


def evaluate(
    policy: str, task: str, episodes: int = 1000, checkpoint=None, seed: int = EVAL_SEED,
    env_params: jaxgrid.EnvParams | None = None,
) -> dict:  # fmt: skip
    """Run the episodes and return {"rows": summarize(...), "raw": per-episode arrays, ...}."""
    env_params = env_params or jaxgrid.params_for_task(task)
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
    if policy == "model":
        if checkpoint is None:
            raise ValueError("--policy model needs a checkpoint path")
        executor, source = load_executor("model", checkpoint)  # before the episode loop compiles: a bad path fails fast
    else:
        executor, source = Executor(policy, builtin_policy(policy, env_params)), {}
    layouts = eval_layouts(env_params, eval_keys(task, episodes, seed))
    meta = dict(policy=policy, task=task, episodes=episodes, eval_seed=seed, **source)
    result = run_episodes(executor.policy, executor.params, env_params, layouts, jax.random.key(seed), executor.frames)
    return dict(meta, rows=summarize(result, env_params.max_steps), raw={k: np.asarray(v).tolist() for k, v in result.items()})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="train/evaluate.py", description="Evaluate an executor on fixed eval episodes.")
    p.add_argument("checkpoint", nargs="?", default=None, help="run directory, its ckpt/ folder or a step directory")
    p.add_argument("--task", choices=jaxgrid.TASKS, default=None, help="default: the task the checkpoint was trained on")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--policy", choices=POLICIES, default="model",
                   help="model (the checkpoint), oracle (BFS on the full state), explorer (its search on the cells of the "
                        "last 4 views), explorer-all (on every view so far), random (default: model)")  # fmt: skip
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="eval seed (keep the default to compare with reported numbers)")
    p.add_argument("--rooms", type=parse_rooms, default=None, metavar="N[,N...]",
                   help="room counts, e.g. 1 or 2,3,4 (default: the task's)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the rows and per-episode results here")
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error("--episodes must be positive")
    try:
        task = args.task
        if task is None:
            if args.policy != "model" or args.checkpoint is None:
                raise ValueError("--task is required unless a checkpoint says which task it was trained on")
            task = ckpt.load(args.checkpoint).config.get("ppo", {}).get("task")
            if task not in jaxgrid.TASKS:
                raise ValueError(f"checkpoint {args.checkpoint} does not name its task; pass --task")
        overrides = {} if args.rooms is None else {"room_counts": args.rooms}
        env_params = jaxgrid.params_for_task(task, **overrides)
        report = evaluate(args.policy, task, args.episodes, args.checkpoint, args.seed, env_params)
    except (ckpt.CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    source = f" {report['checkpoint']} ({report['trained_env_steps']:,} env steps)" if args.policy == "model" else ""
    header = f"policy {args.policy}{source}, task {task}, {args.episodes} episodes, eval seed {args.seed}"
    print(format_table(report["rows"], header))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
