"""Training recipes side by side on one clock: each recipe's training-episode reward against wall-clock minutes.

    python benchmarks/curves_vs_time.py "PPO from scratch=runs/go-scratch" \\
        "oracle teacher, then PPO=runs/go-imitate+runs/go-imitate-ppo" --out docs/data/goto_object_recipes

A recipe is one run folder or several joined by `+`, run one after another (an imitation run, then the PPO
fine-tune that starts from it): the later stages' minutes and env steps are added to the earlier ones' totals.
Each run's curve.csv gives the points (wall_s, env_steps, mean_return: the last finished training
episodes, so PPO's are sampled at its entropy and imitation's are the learner's greedy ones, under the
teacher's mixture early on). Writes PATH.csv (one row per point) and PATH.png, prints the reward every
`--every` minutes, and `--json` writes that table (one record per recipe and minute).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/curves_vs_time.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.records import write_json  # noqa: E402
from train import curves  # noqa: E402

EXIT_USAGE = 2


class UsageError(ValueError):
    pass


def parse_recipe(text: str) -> tuple[str, list[Path]]:
    """'LABEL=RUN+RUN' -> (label, run folders)."""
    label, sep, runs = text.partition("=")
    if not sep or not label.strip() or not runs.strip():
        raise UsageError(f"recipe {text!r}: write LABEL=RUN or LABEL=RUN+RUN")
    return label.strip(), [Path(r.strip()) for r in runs.split("+")]


def recipe_points(runs: list[Path]) -> dict[str, np.ndarray]:
    """The recipe's curve: minutes, env steps and mean reward x 100, the stages laid end to end."""
    minutes, steps, reward, stage = [], [], [], []
    t0 = s0 = 0.0
    for i, run in enumerate(runs):
        col = curves.read_columns(run / "curve.csv") if (run / "curve.csv").is_file() else None
        if col is None or len(col["wall_s"]) == 0:
            raise UsageError(f"{run}: no curve.csv with rows (is it a run folder of train/ppo.py or train/imitate.py?)")
        minutes.append((t0 + col["wall_s"]) / 60.0)
        steps.append(s0 + col["env_steps"])
        reward.append(100.0 * col["mean_return"])
        stage.append(np.full(len(col["wall_s"]), i))
        t0, s0 = t0 + float(col["wall_s"][-1]), s0 + float(col["env_steps"][-1])
    return dict(minutes=np.concatenate(minutes), env_steps=np.concatenate(steps), reward_x100=np.concatenate(reward),
                stage=np.concatenate(stage))  # fmt: skip


def reward_at(points: dict, minute: float) -> float | None:
    """The last point's reward at or before `minute` (None before the first point and after the recipe ended)."""
    i = np.searchsorted(points["minutes"], minute, side="right") - 1
    ended = minute > points["minutes"][-1] + 1e-9
    return None if i < 0 or ended else float(points["reward_x100"][i])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/curves_vs_time.py", description=__doc__.split("\n\n")[0])
    p.add_argument("recipes", nargs="+", metavar="LABEL=RUN[+RUN...]")
    p.add_argument("--out", required=True, metavar="PATH", help="writes PATH.csv and PATH.png")
    p.add_argument("--every", type=float, default=5.0, help="minutes between the printed rows (default 5)")
    p.add_argument("--title", default="training-episode reward vs wall-clock minutes")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the printed table, one record per cell")
    args = p.parse_args(argv)
    try:
        if args.every <= 0:
            raise UsageError("--every must be positive")
        recipes = [(label, recipe_points(runs)) for label, runs in map(parse_recipe, args.recipes)]
    except UsageError as err:
        print(f"curves_vs_time: {err}", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["recipe", "stage", "wall_min", "env_steps", "mean_reward_x100"])
        for label, pts in recipes:
            for i in range(len(pts["minutes"])):
                w.writerow([label, int(pts["stage"][i]), f"{pts['minutes'][i]:.2f}", int(pts["env_steps"][i]),
                            f"{pts['reward_x100'][i]:.2f}"])  # fmt: skip
    fig, ax = curves.new_figure(1, (8, 4.5))
    for label, pts in recipes:
        ax.plot(pts["minutes"], pts["reward_x100"], label=label)
    ax.set_ylim(0, 100)
    ax.set_ylabel("mean reward x100, last training episodes")
    ax.set_title(args.title)
    curves.finish_axes([ax], "wall-clock minutes")
    curves.save_png(fig, out.with_suffix(".png"))
    end = max(float(pts["minutes"][-1]) for _, pts in recipes)
    marks = list(np.arange(args.every, end + args.every, args.every))
    records = [dict(recipe=label, wall_min=float(m), mean_reward_x100=reward_at(pts, m)) for label, pts in recipes for m in marks]
    width = max(len(label) for label, _ in recipes)
    print(f"{'minutes':<{width}}" + "".join(f"{m:>8.0f}" for m in marks))
    for label, pts in recipes:
        cells = [reward_at(pts, m) for m in marks]
        print(f"{label:<{width}}" + "".join(f"{'-':>8}" if c is None else f"{c:>8.1f}" for c in cells))
    print(f"# wrote {out.with_suffix('.csv')} and {out.with_suffix('.png')}")
    if args.json:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
