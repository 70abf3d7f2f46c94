"""Policy distillation: one executor from the four PPO experts (SPEC A3, Part B 5).

    python train/distill.py                                    # committed teachers, learner from random init
    python train/distill.py --init-from checkpoints/all        # "Distillation from PPO" (Table 9)
    python train/distill.py --init-from checkpoints/all --dagger --rounds 3
    python train/evaluate.py runs/distill-s42 --task all       # evaluates the best checkpoint (held-out loss)

(1) Dataset: `--episodes` fresh episodes per subtask kind, the matching teacher acting
greedily, every step storing the frame-stacked observation and the teacher's softmax
(train/distill_data.py). (2) Learner: the same network trained on KL(teacher || learner)
(train/distill_learner.py), lr 3e-3 x 0.99 per epoch, batch 256, 500 epochs (SPEC Part B
5.3); the parameters with the lowest held-out loss (whole episodes held out) are kept.
(3) `--dagger`: rounds in which the learner plays, the teachers label, the data grows and the
learner is trained again. docs/DESIGN.md, "Distillation", says why failed episodes are kept,
why the data is collected in training semantics and what the optional knobs are for.

Outputs in `--out` (default runs/distill-s<seed>, or runs/distill-ppo-s<seed> with
--init-from): `ckpt/` the best parameters by held-out loss (of the last training phase),
`last/` the final parameters and optimiser state, `curve.csv` and `curve.png`,
`summary.json`. The checkpoints name their task ("all"), so train/evaluate.py and
`ppo.py --init-from` read them. Ctrl-C / SIGTERM stop after the current epoch with `last/`
saved (exit 130 / 143); a distillation run is not resumable.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python train/distill.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrid.missions import KIND_NAMES
from train import checkpoint as ckpt
from train import cli, curves
from train.distill_config import DEFAULT_TEACHERS, NUM_KINDS, DistillConfig, parse_kind_weights  # noqa: F401
from train.distill_data import (  # noqa: F401  (re-exported: the pipeline's pieces are this module's API)
    Dataset, Teachers, collect, concat_datasets, draw_layouts, load_teachers, split_heldout, stack_trees, take,
)  # fmt: skip
from train.distill_learner import (  # noqa: F401
    Learner, capacity, epoch_lr, eval_batches, kl_divergence, make_learner, pad_rows, sharpen,
)  # fmt: skip
from train.executors import load_model
from train.network import NetworkConfig, init_params
from train.run_folder import EXIT_USAGE, HostLoop, RunFolder

CSV_FIELDS = (
    "round", "epoch", "samples_seen", "wall_s", "samples_per_s", "lr", "train_loss", "train_agreement",
    "heldout_loss", "heldout_agreement", "best",
)  # fmt: skip


class Run:
    """The output folder of one distillation run (CSV, plot, checkpoints) and its loop over epochs."""

    def __init__(self, out: Path, cfg: DistillConfig, network: NetworkConfig, extra: dict, log, total_epochs: int = 0,
                 tensorboard: bool = False):  # fmt: skip
        self.out, self.cfg, self.network, self.extra, self.log = Path(out), cfg, network, extra, log
        self.folder = RunFolder(out, "[distill]", log=log, tensorboard=tensorboard)
        self.folder.start_fresh(csv_names=("curve.csv",), also_refuse=("last",))
        self.folder.write_config(self.config())
        self.curve = self.folder.csv("curve.csv", CSV_FIELDS, step="samples_seen")
        self.csv_path = self.curve.path
        self.samples_seen = 0
        self.loop = HostLoop("[distill]", total_epochs or math.inf, log=log)

    @property
    def wall_s(self) -> float:
        return self.loop.elapsed_s

    def config(self) -> dict:
        distill = dict(self.cfg.to_dict(), **self.extra)
        return dict(network=self.network.to_dict(), task="all", distill=distill)

    def save(self, folder: str, params, meta: dict, opt_state=None, max_to_keep: int = 1) -> Path:
        meta = dict(meta, samples_seen=self.samples_seen, wall_s=round(self.wall_s, 2), jax_version=jax.__version__)
        return ckpt.save(self.out / folder, self.samples_seen, params, self.config(), meta, opt_state, max_to_keep)

    def write_row(self, row: dict):
        self.curve.write(row)


def _epoch_line(round_, epoch, epochs, m, h_loss, h_agree, lr, sps, improved) -> str:
    return (
        f"[distill] round {round_} epoch {epoch}/{epochs} "
        f"{'compiling' if epoch == 1 else f'{sps:,.0f} samples/s'} | train KL {m['loss']:.4f} "
        f"agree {m['agreement']:.3f} | held-out KL {h_loss:.4f} agree {h_agree:.3f} | lr {lr:.2e}"
        f"{' | best' if improved else ''}"
    )


def fit(run: Run, params, data: Dataset, train_rows, held_rows, epochs: int, round_: int, key) -> dict:
    """Train the learner for `epochs` on the device dataset; checkpoint the best by held-out loss.

    Returns {"params" (best), "last_params", "best_loss", "best_agreement", "best_epoch", "wall_s"}.
    Without a held-out split the training loss picks the best. A SIGINT / SIGTERM ends it after
    the current epoch (`run.loop.stop_reason` says so)."""
    cfg = run.cfg
    steps = train_rows.size // cfg.batch_size
    if steps == 0:
        raise ValueError(f"the training split has {train_rows.size} samples, fewer than one batch of {cfg.batch_size}")
    learner = make_learner(run.network, cfg.batch_size, cfg.adam_eps, tuple(cfg.kind_weights), cfg.teacher_temperature)
    size = capacity(len(data))  # the data and the row list share one padded size: one compile per size class
    device_data = jax.device_put(jax.tree.map(lambda x: pad_rows(x, size), data))
    train_dev = jnp.asarray(pad_rows(train_rows.astype(np.int32), size))
    held = eval_batches(held_rows, cfg.eval_batch) if held_rows.size else None
    params = jax.tree.map(jnp.array, params)  # a copy: train_epoch donates its inputs
    opt_state = learner.tx.init(params)
    best = dict(best_loss=math.inf, best_agreement=float("nan"), best_epoch=0, params=None)
    t0 = time.perf_counter()
    h_loss = h_agree = float("nan")
    epoch = 0
    with run.loop:
        while epoch < epochs and run.loop.running():
            epoch += 1
            t = time.perf_counter()
            key, k_epoch = jax.random.split(key)
            lr = epoch_lr(cfg, epoch)
            params, opt_state, m = learner.train_epoch(params, opt_state, device_data, train_dev, train_rows.size, lr, k_epoch)
            m = jax.device_get(m)
            dt = time.perf_counter() - t
            if held is not None:
                h_loss, h_agree = map(float, jax.device_get(learner.evaluate(params, device_data, *held)))
            if not np.isfinite(m["loss"]) or (held is not None and not np.isfinite(h_loss)):
                raise FloatingPointError(
                    f"non-finite loss in round {round_} epoch {epoch} (train {m['loss']}, held-out {h_loss}); "
                    "the best checkpoint so far is kept"
                )
            run.loop.advance(1, steps * cfg.batch_size, dt)
            run.samples_seen += steps * cfg.batch_size
            score = h_loss if held is not None else float(m["loss"])
            improved = score < best["best_loss"]
            if improved:
                best = dict(best_loss=score, best_agreement=h_agree, best_epoch=epoch,
                            params=jax.tree.map(jnp.array, params))  # a copy: `params` is donated next epoch
                run.save(ckpt.CKPT_DIR, best["params"], dict(round=round_, epoch=epoch, heldout_loss=h_loss,
                                                             heldout_agreement=h_agree, train_loss=float(m["loss"])))
            sps = steps * cfg.batch_size / dt
            run.write_row(dict(
                round=round_, epoch=epoch, samples_seen=run.samples_seen, wall_s=round(run.wall_s, 2),
                samples_per_s=round(sps), lr=lr, train_loss=float(m["loss"]), train_agreement=float(m["agreement"]),
                heldout_loss=h_loss, heldout_agreement=h_agree, best=int(improved),
            ))  # fmt: skip
            run.log(_epoch_line(round_, epoch, epochs, m, h_loss, h_agree, lr, sps, improved))
            if epoch % 25 == 0 or epoch == epochs:
                plot_curve(run.csv_path, run.out / "curve.png")
    last = run.save("last", params, dict(round=round_, epoch=epoch, heldout_loss=h_loss, heldout_agreement=h_agree),
                    opt_state=opt_state)  # fmt: skip
    best.update(last_params=params, last_path=str(last), wall_s=time.perf_counter() - t0)
    return best


def plot_curve(csv_path: Path, png_path: Path):
    """Train and held-out KL (log scale) and argmax agreement against epochs (all rounds in sequence)."""
    col = curves.read_columns(csv_path)
    if col is None:
        return
    x = np.arange(1, len(col["round"]) + 1)
    fig, (a, b) = curves.new_figure(2, (11, 4))
    a.plot(x, col["train_loss"], label="train KL")
    a.plot(x, col["heldout_loss"], label="held-out KL")
    a.set_yscale("log")
    a.set_title("KL(teacher || learner)")
    b.plot(x, 100 * col["train_agreement"], label="train")
    b.plot(x, 100 * col["heldout_agreement"], label="held-out")
    b.set_ylim(0, 100)
    b.set_title("argmax agreement with the teacher, %")
    rounds = col["round"]
    for ax in (a, b):
        for i in np.flatnonzero(np.diff(rounds)):
            ax.axvline(i + 1.5, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("epoch (DAgger rounds in sequence)")
        ax.legend()
        ax.grid(alpha=0.3)
    curves.save_png(fig, png_path)


def _stats_lines(stats: dict, who: str) -> list[str]:
    lines = [f"{'subtask':<12} {'episodes':>8} {'success %':>9} {'reward x100':>11} {'samples':>9}"]
    for kind in KIND_NAMES:
        s = stats[kind]
        lines.append(
            f"{kind:<12} {s['episodes']:>8} {100 * s['success']:>9.1f} {s['reward_x100']:>11.1f} {s['samples']:>9,}"
        )
    lines.append(f"{who}: {stats['env_steps']:,} env steps in {stats['wall_s']:.1f} s")
    return lines


def _init_learner(cfg: DistillConfig, teachers: Teachers, init_from: str | None, log):
    if init_from is None:
        return init_params(jax.random.fold_in(jax.random.key(cfg.seed), 1), teachers.network)[1]
    model, params, source = load_model(init_from)
    if model.config != teachers.network:
        raise ckpt.CheckpointError(f"--init-from {source.path}: its network config differs from the teachers'")
    log(f"[distill] learner initialised from {source.path} ({ckpt.trained_task(source.config)})")
    return params


def distill(
    cfg: DistillConfig, teacher_paths: dict[str, str], out: str | os.PathLike, init_from: str | None = None,
    tensorboard: bool = False, log=print,
) -> dict:  # fmt: skip
    """The whole run: collect, train, and the DAgger rounds. Returns the summary (also written to
    out/summary.json), with `stopped` and `exit_code` as train/ppo.py's `train`."""
    out = Path(out)
    RunFolder(out, "[distill]", log=log, tensorboard=tensorboard).check_writable()  # fail before any work
    if init_from is not None:
        ckpt.resolve(init_from)
    teachers = load_teachers(teacher_paths)
    params = _init_learner(cfg, teachers, init_from, log)
    total_epochs = cfg.epochs + cfg.dagger_rounds * (cfg.dagger_epochs or cfg.epochs)
    run = Run(out, cfg, teachers.network, dict(teachers=list(teachers.paths), init_from=init_from), log, total_epochs,
              tensorboard)  # fmt: skip
    for kind, path, w in zip(KIND_NAMES, teachers.paths, cfg.kind_weights):
        log(f"[distill] teacher {kind}: {path}" + (f" (KL weight {w:g})" if w != 1.0 else ""))
    k_collect, k_split, k_fit, k_dagger = jax.random.split(jax.random.key(cfg.seed), 4)

    data, stats = collect(cfg, teachers, k_collect, cfg.episodes)
    log(f"[distill] teacher dataset ({'successful episodes only' if cfg.successful_only else 'all episodes'}):")
    for line in _stats_lines(stats, "teachers"):
        log("  " + line)
    train_rows, held_rows = split_heldout(data, cfg.heldout, k_split)
    log(f"[distill] {len(data):,} samples: {train_rows.size:,} train, {held_rows.size:,} held-out "
        f"({np.unique(data.episode[held_rows]).size} episodes)")  # fmt: skip
    summary = dict(
        config=cfg.to_dict(), teachers=dict(zip(KIND_NAMES, teachers.paths)), init_from=init_from,
        teacher_dataset=dict(stats, samples=len(data), train_samples=int(train_rows.size),
                             heldout_samples=int(held_rows.size)),
        rounds=[],
    )  # fmt: skip
    result = fit(run, params, data, train_rows, held_rows, cfg.epochs, 0, k_fit)
    summary["rounds"].append(_round_summary(0, result, len(data), None))

    for r in range(1, cfg.dagger_rounds + 1):
        if run.loop.stop_reason is not None:
            break
        k_c, k_s, k_f = jax.random.split(jax.random.fold_in(k_dagger, r), 3)
        new, stats = collect(cfg, teachers, k_c, cfg.dagger_episodes or cfg.episodes, learner_params=result["params"],
                             successful_only=False, first_episode=int(data.episode.max()) + 1)  # fmt: skip
        log(f"[distill] DAgger round {r}: the learner's own episodes, labelled by the teachers:")
        for line in _stats_lines(stats, "learner"):
            log("  " + line)
        new_train, new_held = split_heldout(new, cfg.heldout, k_s)
        train_rows = np.concatenate([train_rows, new_train + len(data)])
        held_rows = np.concatenate([held_rows, new_held + len(data)])
        data = concat_datasets([data, new])
        log(f"[distill] aggregated: {len(data):,} samples ({train_rows.size:,} train, {held_rows.size:,} held-out)")
        result = fit(run, result["params"], data, train_rows, held_rows, cfg.dagger_epochs or cfg.epochs, r, k_f)
        summary["rounds"].append(_round_summary(r, result, len(data), stats))
    return _finish(run, summary)


def _finish(run: Run, summary: dict) -> dict:
    run.folder.close()
    plot_curve(run.csv_path, run.out / "curve.png")
    summary.update(best_checkpoint=str(ckpt.latest_step_dir(run.out)), wall_s=run.wall_s,
                   stopped=run.loop.stop_reason, exit_code=run.loop.exit_code)  # fmt: skip
    (run.out / "summary.json").write_text(json.dumps(summary, indent=1))
    last = summary["rounds"][-1]
    status = "done" if run.loop.stop_reason is None else f"stopped by {run.loop.stop_reason}"
    run.log(
        f"[distill] {status} in {run.wall_s:.0f} s: best held-out KL {last['best_loss']:.4f} "
        f"agreement {last['best_agreement']:.3f} (round {last['round']} epoch {last['best_epoch']}); "
        f"checkpoint {summary['best_checkpoint']}"
    )
    return summary


def _round_summary(r: int, result: dict, samples: int, learner_stats: dict | None) -> dict:
    d = dict(
        round=r, samples=samples, best_loss=result["best_loss"], best_agreement=result["best_agreement"],
        best_epoch=result["best_epoch"], wall_s=result["wall_s"],
    )  # fmt: skip
    if learner_stats is not None:
        d["learner_rollouts"] = learner_stats
    return d


# --- CLI -----------------------------------------------------------------------------


def parse_teachers(items: list[str] | None) -> dict[str, str]:
    """["pickup=PATH", ...] over the defaults; raises ValueError on a malformed or unknown item."""
    paths = dict(DEFAULT_TEACHERS)
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not path:
            raise ValueError(f"--teachers expects NAME=CKPT items, got {item!r}")
        if name not in DEFAULT_TEACHERS:
            raise ValueError(f"unknown teacher {name!r}; expected one of {', '.join(DEFAULT_TEACHERS)}")
        paths[name] = path
    return paths


def parse_args(argv=None) -> tuple[argparse.Namespace, list[cli.Flag]]:
    p = argparse.ArgumentParser(prog="train/distill.py", description="Distil the four PPO experts into one executor.")
    flags = cli.add_config_flags(p, DistillConfig, title="run config (DistillConfig)")
    g = p.add_argument_group("run")
    g.add_argument("--teachers", nargs="+", metavar="NAME=CKPT",
                   help="teacher checkpoints by subtask (default: "
                        + ", ".join(f"{k}={v}" for k, v in DEFAULT_TEACHERS.items()) + ")")  # fmt: skip
    g.add_argument("--init-from", default=None, metavar="CKPT",
                   help="the learner starts from these parameters (e.g. checkpoints/all); default random init")
    g.add_argument("--dagger", action="store_true", help="run DAgger rounds after the teacher-data training "
                   "(3 unless --dagger-rounds says otherwise)")  # fmt: skip
    g.add_argument("--out", default=None, help="run directory (default: runs/distill[-ppo]-s<seed>)")
    g.add_argument("--json", default=None, metavar="PATH", help="also write the summary here")
    g.add_argument("--tensorboard", action="store_true", help="also write the CSV's scalars to <out>/tb/ (the tb extra)")
    return p.parse_args(argv), flags


def config_from_args(args: argparse.Namespace, flags: list[cli.Flag]) -> DistillConfig:
    rounds = {"dagger_rounds": 3} if args.dagger and args.cfg__dagger_rounds is None else {}
    return cli.config_from_flags(DistillConfig, args, flags, **rounds)


def main(argv=None) -> int:
    """Exit codes: 0 done, 1 non-finite loss, 2 bad input, 130 / 143 stopped by SIGINT / SIGTERM."""
    args, flags = parse_args(argv)
    try:
        cfg = config_from_args(args, flags)
        teachers = parse_teachers(args.teachers)
        out = args.out or f"runs/distill{'-ppo' if args.init_from else ''}-s{cfg.seed}"
        summary = distill(cfg, teachers, out, init_from=args.init_from, tensorboard=args.tensorboard)
    except (ckpt.CheckpointError, ValueError, FloatingPointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1 if isinstance(e, FloatingPointError) else EXIT_USAGE
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return summary["exit_code"]


if __name__ == "__main__":
    sys.exit(main())
