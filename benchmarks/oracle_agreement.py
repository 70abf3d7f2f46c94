"""Where an executor departs from the oracle: how often its greedy action starts a shortest path
(one of the BFS oracle's equally short actions) on its own episodes, split by whether the
mission's target is in view.

    python benchmarks/oracle_agreement.py checkpoints/distilled --task all
    python benchmarks/oracle_agreement.py runs/imitate-all --task goto_object --json out/agree.json
    python benchmarks/oracle_agreement.py explorer --task all    # the expert that sees what the stack shows

The executor plays `train/evaluate.py`'s fixed eval episodes greedily; at every step of an
unfinished episode the oracle (train/oracle.py, full state) gives the set of actions that
start a shortest completion (`oracle_decision`: its own action and every move tied with it)
and its own action. A step is "in view" when the target (the mission's object, or the goal)
is in the newest 7x7 frame, "seen" when it is in any frame of the stack. With the target in
view a shortest action can be read off what the executor sees; out of view the oracle walks
to a place the executor cannot know, so there the share measures how far imitating a
full-state teacher can go through a frame stack (what partial observability costs).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/oracle_agreement.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgrid  # noqa: E402
from jaxgrid import wrappers as W  # noqa: E402
from jaxgrid.missions import KIND_NAMES, MISSION_KIND  # noqa: E402
from jaxgrid.observation import target_in_frames  # noqa: E402
from train.evaluate import eval_keys, eval_layouts  # noqa: E402
from train.executors import EXPERTS, make_executor, stateful  # noqa: E402
from train.oracle import oracle_decision  # noqa: E402


@functools.lru_cache(maxsize=None)
def _episodes_fn(policy, env_params: jaxgrid.EnvParams, frames: int):
    step = jax.vmap(jaxgrid.step, in_axes=(0, 0, 0, None))

    init_memory, act = stateful(policy)

    @jax.jit
    def run(policy_params, states, obs, key):
        stacked = jax.vmap(lambda o: W.stack_first(o, frames))(obs)
        n = states.step_count.shape[0]

        def body(carry, _):
            state, stacked, active, reward, memory, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            action, memory = act(policy_params, state, stacked, k_act, memory)
            label, allowed = jax.vmap(oracle_decision)(state)
            shortest = jnp.take_along_axis(allowed, action[:, None], axis=1)[:, 0]
            hits = target_in_frames(stacked.image, stacked.mission_id)  # (E, frames)
            record = dict(oracle=action == label, optimal=shortest, in_view=hits[:, -1], seen=hits.any(-1), active=active)
            state, obs, r, terminated, truncated, _ = step(jax.random.split(k_env, n), state, action, env_params)
            stacked = jax.vmap(W.stack_push)(stacked, obs)
            reward = reward + jnp.where(active, r, 0.0)
            active = active & ~(terminated | truncated)
            return (state, stacked, active, reward, memory, key), record

        init = (states, stacked, jnp.ones(n, bool), jnp.zeros(n, jnp.float32), init_memory(states), key)
        (_, _, _, reward, _, _), records = jax.lax.scan(body, init, None, length=env_params.max_steps)
        return reward, records

    return run


def agreement_rows(reward: np.ndarray, records: dict, mission_id: np.ndarray) -> list[dict]:
    """One row per subtask kind present (and "overall"): steps, share in view, the share of shortest
    actions in and out of view, and the plain agreement with the oracle's own action."""
    kinds = MISSION_KIND[mission_id]
    active = records["active"]
    groups = [(KIND_NAMES[k], kinds == k) for k in range(len(KIND_NAMES)) if np.any(kinds == k)]
    if len(groups) > 1:
        groups.append(("overall", np.ones_like(kinds, bool)))
    rows = []
    for name, episodes in groups:
        mask = active & episodes[None, :]

        def pct(where, what="optimal"):
            where = mask & where
            return round(100 * float(records[what][where].mean()), 1) if where.any() else None

        rows.append(dict(
            subtask=name, episodes=int(episodes.sum()), reward_x100=round(100 * float(reward[episodes].mean()), 1),
            steps=int(mask.sum()), in_view_pct=round(100 * float(records["in_view"][mask].mean()), 1),
            oracle_action_pct=pct(True, "oracle"), optimal_pct=pct(True), optimal_in_view_pct=pct(records["in_view"]),
            optimal_seen_not_in_view_pct=pct(records["seen"] & ~records["in_view"]), optimal_never_seen_pct=pct(~records["seen"]),
        ))  # fmt: skip
    return rows


def format_rows(rows: list[dict], header: str) -> str:
    cols = ("subtask", "episodes", "reward_x100", "steps", "in_view_pct", "oracle_action_pct", "optimal_pct",
            "optimal_in_view_pct", "optimal_seen_not_in_view_pct", "optimal_never_seen_pct")  # fmt: skip
    names = ("subtask", "episodes", "reward x100", "steps", "in view %", "= oracle %", "shortest %",
             "shortest, in view %", "shortest, seen before %", "shortest, never seen %")  # fmt: skip
    widths = [max(len(n), 8) for n in names]
    lines = [header, "  ".join(n.rjust(w) for n, w in zip(names, widths))]
    for r in rows:
        lines.append("  ".join(("-" if r[c] is None else str(r[c])).rjust(w) for c, w in zip(cols, widths)))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/oracle_agreement.py", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="an executor checkpoint (run folder, ckpt/ folder or step directory), or a "
                   f"built-in expert: {', '.join(EXPERTS)} (the explorers' agreement is the ceiling of what a learner "
                   "that sees as much can reach)")
    p.add_argument("--task", default="all", choices=jaxgrid.TASKS)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--json", metavar="PATH", help="write one record per row")
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error("--episodes must be positive")
    executor, meta = make_executor(args.checkpoint, args.checkpoint)
    if executor is None:
        print(f"error: {meta.removeprefix('skipped: ')}", file=sys.stderr)
        return 2
    meta = dict(meta, checkpoint=meta["checkpoint"] or args.checkpoint)
    env_params = jaxgrid.params_for_task(args.task)
    states, obs = eval_layouts(env_params, eval_keys(args.task, args.episodes))
    reward, records = jax.device_get(
        _episodes_fn(executor.policy, env_params, executor.frames)(executor.params, states, obs, jax.random.key(0))
    )
    rows = agreement_rows(np.asarray(reward), {k: np.asarray(v) for k, v in records.items()}, np.asarray(states.mission_id))
    print(format_rows(rows, f"{meta['checkpoint']} on {args.task}, {args.episodes} eval episodes (greedy): % of "
                      "steps whose action is the oracle's, or one of its equally short ones"))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps([dict(r, checkpoint=meta["checkpoint"], task=args.task) for r in rows], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
