"""The output of benchmarks/hierarchical.py: its three tables, the per-episode CSV / JSON and the GIFs.

Rows are `benchmarks.hierarchical.Row`s (label, planner, executor, the episode logs of
train/hierarchy.py) and the records `row_record` made of them; nothing here runs an episode.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import jax
import numpy as np

import jaxgrid
from jaxgrid.constants import DONE
from jaxgrid.render import episode_caption, render, write_gif
from train.episode_log import replay

GIF_FRAME_MS, GIF_LAST_FRAME_MS = 150, 1500
# SPEC Part B 8: the paper's Table 11 (the first 10 episodes), printed above ours.
PAPER_TABLE_11 = (
    ("No Language Model (paper)", (0, 0.95537, 0, 0, 0.72479, 0.82893, 0, 0.86612, 0, 0.95537)),
    ("Distilled PPO (paper)", (0.73223, 0.94793, 0.72479, 0, 0.75634, 0.75233, 0.57603, 0, 0, 0.96281)),
    ("PPO (paper README)", (0, 0.94864, 0, 0, 0.71276, 0.73223, 0, 0, 0, 0.94360)),
    ("MoE (paper README)", (0.74711, 0.94694, 0.72378, 0, 0.71574, 0.72143, 0, 0.87413, 0, 0.95188)),
)



def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


# --- the tables ----------------------------------------------------------------------------


def _ci(values, scale=1.0, fmt="5.1f") -> str:
    return f"[{values[0] * scale:{fmt}}, {values[1] * scale:{fmt}}]"


def format_table_10(records: list[dict], episodes: int, seed: int) -> str:
    lines = [
        f"Table 10: complex missions (2-4 rooms, locked doors p=0.5, boxed keys p=0.5), {episodes} episodes, eval seed {seed}",
        f"{'row':34} {'reward x100 [95% CI]':22} {'success % [95% CI]':22} {'paper':>18} {'steps':>6} {'plan_s':>8} {'exec_s':>7} {'compile_s':>9}",
    ]  # fmt: skip
    for r in records:
        if r.get("skipped"):
            lines.append(f"{r['row']:34} {r['reason']}")
            continue
        reward = f"{r['mean_reward_x100']:5.1f} {_ci(r['mean_reward_x100_ci95'])}"
        success = f"{r['success_rate'] * 100:5.1f} {_ci(r['success_rate_ci95'], 100)}"
        paper = f"{r['paper_mean_reward_x100']} {r['paper_name']}" if r["paper_name"] else "-"
        plan = f"{r['plan_s']:8.2f}" if r["planner"] else f"{'-':>8}"
        lines.append(f"{r['row']:34} {reward:22} {success:22} {paper:>18} {r['mean_steps']:6.1f} {plan} {r['exec_s']:7.2f} "
                     f"{r['compile_s']:9.1f}")  # fmt: skip
    lines.append("paper: the paper's Table 10 (PPO = qwen3:30b planner + the all executor; No LM = end-to-end PPO; "
                 "likely 10-episode means, Table 11). plan_s: planner time for the row's distinct scenes.")
    return "\n".join(lines)


def format_table_11(records: list[dict]) -> str:
    lines = ["Table 11: reward of each of the first 10 episodes",
             f"{'row':34} " + " ".join(f"{i + 1:>5}" for i in range(10)) + "   mean"]  # fmt: skip
    for name, values in PAPER_TABLE_11:
        lines.append(f"{name:34} " + " ".join(f"{v:5.3f}" for v in values) + f"  {np.mean(values):5.3f}")
    for r in records:
        if r.get("skipped"):
            continue
        values = r["first10_rewards"]
        cells = [f"{v:5.3f}" for v in values] + [f"{'-':>5}"] * (10 - len(values))
        lines.append(f"{r['row']:34} " + " ".join(cells) + f"  {np.mean(values):5.3f}")
    return "\n".join(lines)


def format_attribution(records: list[dict]) -> str:
    lines = ["Failure attribution (first fault of every failed episode)",
             f"{'row':34} {'failed':>6} {'invalid':>7} {'wrong':>6} {'executor':>8} {'timeout':>7}  executor failures by subtask "
             f"(number:type), timeouts by type; first-plan paths"]  # fmt: skip
    for r in records:
        if r.get("skipped"):
            continue
        f = r["failures"]
        detail = ", ".join(f"#{k} {v}" for k, v in r["executor_failures_by_subtask"].items()) or "-"
        timeouts = ", ".join(f"{k} {v}" for k, v in r["timeouts_by_kind"].items()) or "-"
        paths = ", ".join(f"{k} {v}" for k, v in r["first_plan_paths"].items()) or "-"
        extra = f"; unattributed {f['unattributed']}" if f["unattributed"] else ""
        if r.get("first_try_shortest") is not None:
            extra += f"; LLM first try: {r['first_try_valid']} valid, {r['first_try_shortest']} shortest of {r['episodes']}"
        lines.append(f"{r['row']:34} {r['failed']:6d} {f['invalid_plan']:7d} {f['valid_but_wrong_plan']:6d} "
                     f"{f['executor_failure']:8d} {f['timeout']:7d}  exec: {detail}; timeout: {timeouts}; plans: {paths}{extra}")  # fmt: skip
    lines.append("invalid: the plan fails on the true scene and on the text the planner read (or there is no plan); wrong: it "
                 "passes on the text but not on the true scene; executor: a `done` that did not complete subtask #k of a "
                 "plan valid on the true scene; timeout: the 121 steps ran out on that subtask. LLM first try: first plans "
                 "valid with no repair and no fallback, and of those as short as the symbolic planner's.")  # fmt: skip
    return "\n".join(lines)


# --- per-episode files and GIFs -----------------------------------------------------------


def episode_rows(rows, seed: int) -> list[dict]:
    out = []
    for row in rows:
        for log in row.logs:
            rec = log.record()
            out.append(dict(row=row.label, planner=row.planner.label if row.planner else None, executor=row.executor,
                            eval_seed=seed, **rec))  # fmt: skip
    return out


def write_csv(path: Path, episodes: list[dict]) -> None:
    fields = ["row", "planner", "executor", "episode", "eval_seed", "reward", "success", "steps", "end", "attribution",
              "failed_subtask", "failed_kind", "plans", "first_plan", "first_plan_path", "first_plan_valid",
              "first_plan_valid_true", "subtasks"]  # fmt: skip
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for e in episodes:
            first = e["plans"][0] if e["plans"] else None
            writer.writerow(dict(
                row=e["row"], planner=e["planner"], executor=e["executor"], episode=e["episode"], eval_seed=e["eval_seed"],
                reward=f"{e['reward']:.5f}", success=int(e["success"]), steps=e["steps"], end=e["end"],
                attribution=e["attribution"] or "", failed_subtask=e["failed_subtask"] or "", failed_kind=e["failed_kind"] or "",
                plans=len(e["plans"]),
                first_plan="; ".join(first["steps"]) if first and first["steps"] else "",
                first_plan_path=first["path"] if first else "", first_plan_valid=int(first["valid"]) if first else "",
                first_plan_valid_true=int(first["valid_true"]) if first else "",
                subtasks="; ".join(f"{s['subtask']}={s['outcome']}@{s['step']}" for s in e["subtasks"]),
            ))  # fmt: skip


def gif_choices(logs) -> list[tuple[str, object]]:
    """One success and the first failure of each attribution category."""
    chosen, seen = [], set()
    for log in logs:
        kind = "success" if log.success else log.attribution
        if kind not in seen:
            seen.add(kind)
            chosen.append((kind, log))
    return chosen


def subtask_labels(log) -> list[str]:
    """The caption note for each handed-over subtask, in the order the loop handed them over."""
    labels = []
    if not log.plans:
        return [f"end-to-end: {jaxgrid.MISSIONS[log.missions[0]]}"] if log.missions else []
    for p, plan in enumerate(log.plans):
        steps = plan.steps or ()
        for j in range(len(steps)):
            labels.append(f"subtask {j + 1}/{len(steps)} of plan {p + 1} ({plan.path})")
    return labels


def write_episode_gif(path: Path, state, log, env_params, tile: int = 24) -> None:
    """Replay one logged episode from its first `state` into a captioned GIF (the subtask on every frame)."""
    labels = subtask_labels(log)
    frames, switches, total = [], 0, 0.0
    prev = DONE
    mission = jaxgrid.MISSIONS[int(state.mission_id)]
    for state, action, reward in replay(state, log, env_params):
        if action is not None:
            switches += prev == DONE
            prev = action
            total += reward
        note = labels[max(switches - 1, 0)] if labels else "no plan"
        if action is not None and len(frames) == len(log.actions):
            note = f"episode over: {log.end}, reward {total:.2f}" + (f", {log.attribution}" if log.attribution else "")
            if log.failed_subtask:
                note += f" on subtask {log.failed_subtask} ({log.failed_kind})"
        caption = episode_caption(state, env_params, action=action, reward=reward, mission=mission, note=note)
        frames.append(render(state, env_params, tile=tile, caption=caption))
    if abs(total - log.reward) > 1e-6:
        raise RuntimeError(f"replay of episode {log.episode} gave reward {total}, the loop {log.reward}")
    write_gif(path, frames, GIF_FRAME_MS, GIF_LAST_FRAME_MS)


def write_outputs(out: Path, rows, layouts, env_params, seed: int, gifs: bool = True) -> list[Path]:
    """episodes.csv and episodes.json of every row under `out`, and (gifs) per row one success and the
    first failure of each kind as GIFs under out/gifs/<row>/. Returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    episodes = episode_rows(rows, seed)
    write_csv(out / "episodes.csv", episodes)
    (out / "episodes.json").write_text(json.dumps(episodes) + "\n")
    written = [out / "episodes.csv", out / "episodes.json"]
    if not gifs:
        return written
    states = jax.device_get(layouts[0])
    for row in rows:
        for kind, log in gif_choices(row.logs):
            path = out / "gifs" / slug(row.label) / f"ep{log.episode:04d}_{kind}.gif"
            write_episode_gif(path, jax.tree.map(lambda a: a[log.episode], states), log, env_params)
            written.append(path)
    return written
