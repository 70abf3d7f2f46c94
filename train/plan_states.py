"""Subtask start states of complex missions: where the hierarchical loop hands the executor a subtask.

    python train/plan_states.py --episodes 20000 --out runs/plan_starts.npz
    python train/ppo.py --task all --start-states runs/plan_starts.npz --start-fraction 1.0 ...

Why. The subtask executors train, as in the paper, on fresh worlds whose between-room doors
are never locked, each subtask from a fresh start with empty hands. In a complex mission the
executor meets states those worlds never produce: a locked door between rooms to toggle with
its key in hand, a key that came out of a box, the goal behind a door it has just opened. The
benchmark's attribution puts most failures there (timeouts on toggle and on the final
go-to-goal). This module plays complex missions with the symbolic planner and the oracle
executor (the 100% ceiling), snapshots the world at every subtask hand-over and saves the
snapshots as fresh subtask episodes (mission set, step count 0, toggle flag clear) in the
file format of `train/start_states.py`; `train/ppo.py --start-states` draws a fraction of its
training episodes from them (`jaxgrid.wrappers.with_fixed_rows`).

The layouts come from `--seed`'s own keys, never the evaluation keys (train/evaluate.py's
EVAL_SEED folds in the task index), so the benchmark's 1000 episodes are not trained on.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python train/plan_states.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np

import jaxgrid
from jaxgrid.constants import DONE
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train.hierarchy import select_rows
from train.start_states import save


TASK = "complex"


@functools.lru_cache(maxsize=None)
def _replay_fn(params: jaxgrid.EnvParams):
    """Jitted: (first states (E,), actions (E, T), missions (E, T)) -> (states (T, E) as each step
    begins, hand-over mask (T, E), the view (T, E, 7, 7, 3) and direction (T, E) as each step begins:
    the frames the loop's frame stack holds). The world is deterministic, so the logged actions
    reproduce the episodes; -1 marks steps after an episode's end."""
    step = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))
    set_mission = jax.vmap(jaxgrid.set_mission, in_axes=(0, 0, None))

    def run(states, actions, missions):
        def body(carry, x):
            state, previous = carry
            action, mission = x
            live = mission >= 0
            handover = live & (previous == DONE)  # the loop hands over a subtask at t=0 and after every `done`
            state = select_rows(handover, set_mission(state, jnp.maximum(mission, 0), params)[0], state)
            snapshot = state
            view = jax.vmap(jaxgrid.observe, in_axes=(0, None))(state, params.see_through_walls)
            stepped = step(None, state, jnp.maximum(action, 0), params)[0]
            return (select_rows(live, stepped, state), action), (snapshot, handover, view.image, view.direction)

        first = jnp.full(actions.shape[0], DONE, jnp.int32)
        _, out = jax.lax.scan(body, (states, first), (actions.T, missions.T))
        return out

    return jax.jit(run)


def as_fresh_subtask(states: jaxgrid.EnvState) -> jaxgrid.EnvState:
    """Hand-over snapshots as the first state of a subtask episode (its own step budget)."""
    return states.replace(step_count=jnp.zeros_like(states.step_count), toggled_target=jnp.zeros_like(states.toggled_target))


def collection_keys(episodes: int, seed: int) -> jax.Array:
    """Layout keys of the collection (disjoint from train/evaluate.py's eval keys by construction:
    those fold the task index into EVAL_SEED's key; these fold in a tag of their own)."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), 0x51A7), episodes)


HISTORY = 15  # frames kept before each start: what a 16-frame stack holds besides the newest


def frames_before(images: np.ndarray, directions: np.ndarray, t: np.ndarray, e: np.ndarray, history: int = HISTORY):
    """The `history` frames before step t[i] of episode e[i], oldest first, from the views (T, E, 7, 7, 3) and
    directions (T, E) as each step began: (image (N, history, 7, 7, 3), direction one-hot (N, history, 4)) uint8,
    zero frames before the episode's start (as the loop's stack has)."""
    steps = t[:, None] - history + np.arange(history)  # (N, history)
    valid = steps >= 0
    image = np.where(valid[..., None, None, None], images[np.maximum(steps, 0), e[:, None]], 0).astype(np.uint8)
    one_hot = np.eye(4, dtype=np.uint8)[directions[np.maximum(steps, 0), e[:, None]]]
    return image, np.where(valid[..., None], one_hot, 0).astype(np.uint8)


def collect(episodes: int, seed: int = 0, chunk: int = 2000, log=print) -> tuple[jaxgrid.EnvState, dict, tuple]:
    """Play `episodes` complex missions (symbolic planner + oracle executor) and return every
    subtask hand-over as a fresh subtask start (EnvState with leading axis = starts), a summary and
    the frames the loop's stack held before each (`frames_before`; the oracle's, in place of a
    learner's: the world, not the executor, decides most of what was in view)."""
    from planner.symbolic import SymbolicPlanner
    from planner.verify import verify
    from train.evaluate import eval_layouts
    from train.executors import Executor, oracle_policy
    from train.hierarchy import run_hierarchical

    if episodes <= 0 or chunk <= 0:
        raise ValueError(f"episodes and chunk must be positive, got {episodes} and {chunk}")
    env_params = jaxgrid.params_for_task(TASK)
    replay_params = env_params.replace(hierarchical=True)
    keys = collection_keys(episodes, seed)
    oracle, planner = Executor("oracle", oracle_policy), SymbolicPlanner()
    parts, histories, rewards, start = [], [], [], time.perf_counter()
    for lo in range(0, episodes, chunk):
        states, obs = eval_layouts(env_params, keys[lo : lo + chunk])
        logs, _ = run_hierarchical(oracle, planner, verify, env_params, (states, obs), jax.random.key(seed + lo))
        width = max(len(episode.actions) for episode in logs)
        actions = np.full((len(logs), width), -1, np.int32)
        missions = np.full((len(logs), width), -1, np.int32)
        for i, episode in enumerate(logs):
            actions[i, : len(episode.actions)] = episode.actions
            missions[i, : len(episode.missions)] = episode.missions
        snapshots, handovers, images, directions = _replay_fn(replay_params)(states, jnp.asarray(actions), jnp.asarray(missions))
        t, e = np.nonzero(np.asarray(handovers))
        # gather the hand-over rows where the snapshots are; only those come to the host
        parts.append(jax.device_get(jax.tree.map(lambda a: a[t, e], snapshots)))
        histories.append(frames_before(np.asarray(images), np.asarray(directions), t, e))
        rewards += [episode.reward for episode in logs]
        log(f"[plan_states] {lo + len(logs):,}/{episodes:,} episodes, {sum(len(p.step_count) for p in parts):,} "
            f"starts, {time.perf_counter() - start:.0f} s")  # fmt: skip
    starts = as_fresh_subtask(jax.tree.map(lambda *a: np.concatenate(a), *parts))
    kinds = np.asarray(MISSION_KIND)[np.asarray(starts.mission_id)]
    summary = dict(
        episodes=episodes, seed=seed, starts=int(kinds.size),
        starts_by_kind={name: int((kinds == k).sum()) for k, name in enumerate(KIND_NAMES)},
        oracle_success=float(np.mean(np.asarray(rewards) > 0)), oracle_mean_reward_x100=100 * float(np.mean(rewards)),
        collect_s=time.perf_counter() - start,
    )  # fmt: skip
    history = tuple(np.concatenate(h) for h in zip(*histories))
    return starts, summary, history


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="train/plan_states.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=20000, help="complex missions to play (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=2000, help="episodes per batch")
    p.add_argument("--out", type=Path, default=Path("runs/plan_starts.npz"))
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="the summary as JSON")
    args = p.parse_args(argv)
    try:
        starts, summary, history = collect(args.episodes, args.seed, args.chunk)
    except ValueError as err:
        print(f"train/plan_states.py: error: {err}", file=sys.stderr)
        return 2
    save(args.out, starts, summary, history)
    print(f"{'kind':<12} {'starts':>8}")
    for name, count in summary["starts_by_kind"].items():
        print(f"{name:<12} {count:>8,}")
    print(f"{'total':<12} {summary['starts']:>8,}   from {summary['episodes']:,} episodes "
          f"(oracle success {100 * summary['oracle_success']:.2f}%, {summary['collect_s']:.0f} s) -> {args.out}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
