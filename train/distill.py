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
`summary.json`, `rounds/` each finished round's best (the next DAgger round's player). The
checkpoints name their task ("all"), so train/evaluate.py and `ppo.py --init-from` read them.
`last/` is also written every `--ckpt-minutes` and when Ctrl-C / SIGTERM stop the run after the
current epoch (exit 130 / 143); `--resume` continues from it bit for bit: the datasets are
collected again from the same keys (and, for DAgger rounds, the saved players), then training
goes on from the saved parameters, optimiser state, key and best-so-far.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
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
                 tensorboard: bool = False, resumed: ckpt.Checkpoint | None = None, ckpt_minutes: float = 5.0):  # fmt: skip
        self.out, self.cfg, self.network, self.extra, self.log = Path(out), cfg, network, extra, log
        self.folder = RunFolder(out, "[distill]", log=log, tensorboard=tensorboard)
        meta = {} if resumed is None else resumed.meta
        if resumed is None:
            self.folder.start_fresh(csv_names=("curve.csv",), also_refuse=("last",))
            self.folder.write_config(self.config())
        else:
            self.folder.cut_csv("curve.csv", "samples_seen", meta["samples_seen"])
            self._drop_saved_after(meta["round"] + meta["round_done"], meta["samples_seen"])
        self.curve = self.folder.csv("curve.csv", CSV_FIELDS, step="samples_seen")
        self.csv_path = self.curve.path
        self.samples_seen, self.wall0 = meta.get("samples_seen", 0), meta.get("wall_s", 0.0)
        self.loop = HostLoop("[distill]", total_epochs or math.inf, done=meta.get("epochs_done", 0),
                             ckpt_minutes=ckpt_minutes, log=log)  # fmt: skip
        self.last_saved_at: int | None = meta.get("samples_seen")

    @property
    def wall_s(self) -> float:
        return self.wall0 + self.loop.elapsed_s

    def _drop_saved_after(self, round_: int, samples_seen: int):
        """A killed run may have saved a best (`ckpt/`) or a finished round (`rounds/`, from `round_` on) after
        its `last/`; the resumed run redoes that work exactly and saves them again, so they go."""
        if not self.folder.lead:
            return
        late = [p for p in ckpt.step_dirs(self.out / ckpt.CKPT_DIR) if int(p.name) > samples_seen]
        late += [p for p in ckpt.step_dirs(self.out / "rounds") if int(p.name) >= round_]
        for p in late:
            shutil.rmtree(p)

    def config(self) -> dict:
        distill = dict(self.cfg.to_dict(), **self.extra)
        return dict(network=self.network.to_dict(), task="all", distill=distill)

    def save(self, folder: str, params, meta: dict, opt_state=None, max_to_keep: int = 1, run_state=None) -> Path:
        meta = dict(meta, samples_seen=self.samples_seen, wall_s=round(self.wall_s, 2), jax_version=jax.__version__)
        return ckpt.save(self.out / folder, self.samples_seen, params, self.config(), meta, opt_state, max_to_keep,
                         run_state=run_state)  # fmt: skip

    def write_row(self, row: dict):
        self.curve.write(row)

    def save_last(self, params, opt_state, key, round_: int, epoch: int, best: dict, h_loss: float, h_agree: float,
                  round_done: bool):  # fmt: skip
        """`last/`: what `--resume` continues from (skipped when this epoch is already saved)."""
        if self.last_saved_at == self.samples_seen:
            return
        meta = dict(round=round_, epoch=epoch, round_done=round_done, epochs_done=self.loop.done, key=np.asarray(jax.random.key_data(key)).tolist(),
                    heldout_loss=h_loss, heldout_agreement=h_agree, best_loss=best["best_loss"],
                    best_agreement=best["best_agreement"], best_epoch=best["best_epoch"])  # fmt: skip
        run_state = dict(best=best["params"] if best["params"] is not None else params)  # the round's best so far
        self.save("last", params, meta, opt_state=opt_state, run_state=run_state)
        self.last_saved_at = self.samples_seen


def _epoch_line(round_, epoch, epochs, m, h_loss, h_agree, lr, sps, improved) -> str:
    return (
        f"[distill] round {round_} epoch {epoch}/{epochs} "
        f"{'compiling' if epoch == 1 else f'{sps:,.0f} samples/s'} | train KL {m['loss']:.4f} "
        f"agree {m['agreement']:.3f} | held-out KL {h_loss:.4f} agree {h_agree:.3f} | lr {lr:.2e}"
        f"{' | best' if improved else ''}"
    )


def fit(run: Run, params, data: Dataset, train_rows, held_rows, epochs: int, round_: int, key,
        resumed: ckpt.Checkpoint | None = None) -> dict:  # fmt: skip
    """Train the learner for `epochs` on the device dataset; checkpoint the best by held-out loss.

    Returns {"params" (best), "last_params", "best_loss", "best_agreement", "best_epoch", "wall_s"}.
    Without a held-out split the training loss picks the best. A SIGINT / SIGTERM ends it after
    the current epoch (`run.loop.stop_reason` says so). `resumed` (`last/` of this round) continues
    after its epoch with its parameters, optimiser state and key, and the round's best from `ckpt/`."""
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
    if resumed is not None:
        state = ckpt.load(run.out / "last", params_like=params, opt_state_like=opt_state, run_state_like=dict(best=params))
        params, opt_state, m = state.params, state.opt_state, resumed.meta
        epoch, h_loss, h_agree = m["epoch"], m["heldout_loss"], m["heldout_agreement"]
        key = jax.random.wrap_key_data(jnp.asarray(m["key"], jnp.uint32))
        best = dict(best_loss=m["best_loss"], best_agreement=m["best_agreement"], best_epoch=m["best_epoch"],
                    params=state.run_state["best"])  # fmt: skip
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
            if run.loop.checkpoint_due() and epoch < epochs:
                run.save_last(params, opt_state, key, round_, epoch, best, h_loss, h_agree, False)
    if epoch == epochs and best["params"] is not None:  # the round is over: its best plays the next DAgger round
        ckpt.save(run.out / "rounds", round_, best["params"], run.config(),
                  dict(round=round_, best_loss=best["best_loss"], best_agreement=best["best_agreement"],
                       best_epoch=best["best_epoch"]), max_to_keep=None)  # fmt: skip
    run.save_last(params, opt_state, key, round_, epoch, best, h_loss, h_agree, epoch == epochs)
    best.update(last_params=params, last_path=str(run.out / "last"), wall_s=time.perf_counter() - t0)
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
    tensorboard: bool = False, log=print, resume: bool = False, ckpt_minutes: float = 5.0,
) -> dict:  # fmt: skip
    """The whole run: collect, train, and the DAgger rounds. Returns the summary (also written to
    out/summary.json), with `stopped` and `exit_code` as train/ppo.py's `train`. `resume` continues
    the run in `out` from `last/` (the caller passes the saved config: `resumed_run`)."""
    out = Path(out)
    RunFolder(out, "[distill]", log=log, tensorboard=tensorboard).check_writable()  # fail before any work
    if init_from is not None:
        ckpt.resolve(init_from)
    resumed = ckpt.load(out / "last") if resume else None
    teachers = load_teachers(teacher_paths)
    params = _init_learner(cfg, teachers, init_from if resumed is None else None, log)
    round_epochs = [cfg.epochs] + [cfg.dagger_epochs or cfg.epochs] * cfg.dagger_rounds
    run = Run(out, cfg, teachers.network, dict(teachers=list(teachers.paths), init_from=init_from), log, sum(round_epochs),
              tensorboard, resumed, ckpt_minutes)  # fmt: skip
    if resumed is not None:
        log(f"[distill] resuming {out} after round {resumed.meta['round']} epoch {resumed.meta['epoch']} "
            f"(the datasets are collected again from their keys)")  # fmt: skip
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
    result = _round(run, params, data, train_rows, held_rows, round_epochs, 0, k_fit, resumed, None)
    summary["rounds"].append(result["summary"])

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
        result = _round(run, result["params"], data, train_rows, held_rows, round_epochs, r, k_f, resumed, stats)
        summary["rounds"].append(result["summary"])
    return _finish(run, summary)


def _round(run: Run, params, data, train_rows, held_rows, round_epochs, r: int, key, resumed, stats) -> dict:
    """Round `r`'s training; on a resumed run, a round `last/` is past comes from `rounds/<r>` (no training),
    the round it is in continues after its epoch."""
    at = None if resumed is None else (resumed.meta["round"], resumed.meta["round_done"])
    if at is not None and (r < at[0] or (r == at[0] and at[1])):
        done = ckpt.load(run.out / "rounds" / str(r), params_like=params)
        result = dict(done.meta, params=done.params, wall_s=0.0)
    else:
        result = fit(run, params, data, train_rows, held_rows, round_epochs[r], r, key,
                     resumed if at is not None and r == at[0] else None)  # fmt: skip
    result["summary"] = _round_summary(r, result, len(data), stats)
    return result


def _finish(run: Run, summary: dict) -> dict:
    run.folder.close()
    plot_curve(run.csv_path, run.out / "curve.png")
    summary.update(best_checkpoint=str(ckpt.latest_step_dir(run.out)), wall_s=run.wall_s,
                   stopped=run.loop.stop_reason, exit_code=run.loop.exit_code)  # fmt: skip
    (run.out / "summary.json").write_text(json.dumps(summary, indent=1))
    last = summary["rounds"][-1]
    status = "done" if run.loop.stop_reason is None else f"stopped by {run.loop.stop_reason} (--resume continues)"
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
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last/ checkpoint with its saved config, teachers and "
                        "init; other config flags are refused")  # fmt: skip
    g.add_argument("--ckpt-minutes", type=float, default=5.0, help="minutes between last/ checkpoints (default: 5)")
    g.add_argument("--tensorboard", action="store_true", help="also write the CSV's scalars to <out>/tb/ (the tb extra)")
    return p.parse_args(argv), flags


def config_from_args(args: argparse.Namespace, flags: list[cli.Flag]) -> DistillConfig:
    rounds = {"dagger_rounds": 3} if args.dagger and args.cfg__dagger_rounds is None else {}
    return cli.config_from_flags(DistillConfig, args, flags, **rounds)


def resumed_run(out: Path, args: argparse.Namespace, flags: list[cli.Flag]) -> tuple[DistillConfig, dict, str | None]:
    """The saved (config, teachers, init_from) of the run in `out` for --resume; a flag that would change
    them is a ValueError."""
    saved = ckpt.load(out / "last").config.get("distill")
    if saved is None:
        raise ValueError(f"--resume: {out} is not a train/distill.py run (its last/ checkpoint has no distill config)")
    fields = {f.name for f in dataclasses.fields(DistillConfig)}
    cfg = DistillConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in fields})
    changed = cli.conflicts(args, flags, cfg) + [f"--{n.replace('_', '-')}" for n in ("teachers", "init_from", "dagger")
                                                  if getattr(args, n)]  # fmt: skip
    if changed:
        raise ValueError(f"--resume continues {out} with its saved config; these flags would change it: {', '.join(changed)}")
    return cfg, dict(zip(KIND_NAMES, saved["teachers"])), saved.get("init_from")


def main(argv=None) -> int:
    """Exit codes: 0 done, 1 non-finite loss, 2 bad input, 130 / 143 stopped by SIGINT / SIGTERM."""
    args, flags = parse_args(argv)
    try:
        if args.resume:
            if args.out is None:
                raise ValueError("--resume needs --out, the run folder to continue")
            cfg, teachers, init_from = resumed_run(Path(args.out), args, flags)
        else:
            cfg, teachers, init_from = config_from_args(args, flags), parse_teachers(args.teachers), args.init_from
        out = args.out or f"runs/distill{'-ppo' if init_from else ''}-s{cfg.seed}"
        summary = distill(cfg, teachers, out, init_from=init_from, tensorboard=args.tensorboard, resume=args.resume,
                          ckpt_minutes=args.ckpt_minutes)  # fmt: skip
    except (ckpt.CheckpointError, ValueError, FloatingPointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1 if isinstance(e, FloatingPointError) else EXIT_USAGE
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return summary["exit_code"]


if __name__ == "__main__":
    sys.exit(main())
