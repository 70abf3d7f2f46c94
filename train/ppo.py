"""PPO for the executor: `python train/ppo.py --task toggle` trains one (20M env steps, SPEC B4 defaults).

    python train/ppo.py --task toggle                       # 20M env steps, SPEC B4 defaults
    python train/ppo.py --task pickup --init-from runs/all  # fine-tune (Table 7)
    python train/ppo.py --task toggle --out runs/t --resume # continue a stopped or killed run
    python train/ppo.py --help                              # every PPOConfig field is a flag

The algorithm is SB3's PPO with the original's hyperparameters (train/ppo_algorithm.py); the
jitted update (rollout + GAE + epochs x minibatches, data parallel over all devices) is
train/ppo_update.py, the config train/ppo_config.py, the host loop and CLI train/update_loop.py
(it only logs, writes the CSV and plot, checks for non-finite losses and checkpoints). This
module names PPO's metrics and plot and re-exports the PPO API. Several hosts:
`--coordinator HOST:PORT --num-processes N --process-id I` on every process
(train/distributed.py). `--hparams FILE.json` sets the Hyperparams fields from a file (e.g. a
PBT result).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/ppo.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from train import curves, update_loop
from train.ppo_algorithm import gae, learning_rate, make_optimizer, normalize_advantages, ppo_loss, shuffled_indices
from train.ppo_config import HYPER_FIELDS, Hyperparams, PPOConfig, read_hparams, task_mission_ids
from train.ppo_update import RECENT, PPOFunctions, Runner, Transition, make_mesh, make_update, runner_shardings
from train.run_folder import TrainingDiverged

__all__ = [  # the names other modules and users reach through `train.ppo`
    "CSV_FIELDS", "HYPER_FIELDS", "Hyperparams", "PPO", "PPOConfig", "PPOFunctions", "RECENT", "Runner",
    "TrainingDiverged", "Transition", "gae", "learning_rate", "main", "make_mesh", "make_optimizer", "make_update",
    "normalize_advantages", "plot_curve", "ppo_loss", "read_hparams", "runner_shardings", "shuffled_indices",
    "task_mission_ids", "train",
]  # fmt: skip

LOSS_KEYS = ("total_loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac", "grad_norm", "explained_var")
CSV_FIELDS = ("update", "env_steps", "wall_s", "steps_per_s", "lr", "mean_return", "success", "mean_length",
              "episodes") + LOSS_KEYS  # fmt: skip


def plot_curve(csv_path: Path, png_path: Path, title: str):
    """Mean episode reward x 100 and success (last 100 episodes) against env steps, and the losses."""
    col = curves.read_columns(csv_path)
    if col is None:
        return
    steps = col["env_steps"]
    fig, (a, b, c) = curves.new_figure(3, (15, 4))
    a.plot(steps, 100 * col["mean_return"], label="mean reward x100")
    a.plot(steps, 100 * col["success"], label="success %", alpha=0.6)
    a.set_ylim(0, 100)
    a.set_title(f"{title}: last {RECENT} training episodes")
    b.plot(steps, col["entropy"], label="entropy")
    b.plot(steps, col["explained_var"], label="explained variance")
    b.set_title("policy entropy, value fit")
    for k in ("pg_loss", "v_loss", "approx_kl"):
        c.plot(steps, col[k], label=k)
    c.set_title("losses")
    curves.finish_axes((a, b, c), "env steps")
    curves.save_png(fig, png_path)


def _progress(m: dict, i: int) -> str:
    return (
        f"loss {m['total_loss'][i]:.4f} pg {m['pg_loss'][i]:.4f} vf {m['v_loss'][i]:.4f} "
        f"ent {m['entropy'][i]:.3f} kl {m['approx_kl'][i]:.4f} clip {m['clip_frac'][i]:.3f}"
    )


PPO = update_loop.Algorithm(
    name="ppo", script="train/ppo.py", description="Train a jaxgrid executor with PPO.", config_cls=PPOConfig,
    make_update=make_update, csv_fields=CSV_FIELDS[4:], loss_keys=LOSS_KEYS, progress=_progress, plot=plot_curve,
)  # fmt: skip


def train(cfg: PPOConfig, out, **kwargs) -> dict:
    """Run (or continue) a PPO run writing into `out` (train/update_loop.py's `train`)."""
    return update_loop.train(PPO, cfg, out, **kwargs)


def parse_args(argv=None):
    return update_loop.parse_args(PPO, argv)


def resumed_config(args, flags, out: Path) -> PPOConfig:
    return update_loop.resumed_config(PPO, args, flags, out)


def main(argv=None) -> int:
    """Exit codes: 0 done or stopped by --time-limit, 1 diverged, 2 bad input, 130 / 143 stopped by SIGINT / SIGTERM."""
    return update_loop.main(PPO, argv)


if __name__ == "__main__":
    sys.exit(main())
