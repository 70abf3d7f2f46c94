"""The host loop and CLI of a trainer whose jitted core is one update over a `Runner`
(train/ppo_update.py): PPO (train/ppo.py) and oracle imitation (train/imitate.py).

An `Algorithm` names what differs between them: its config dataclass (a `PPOConfig` or a
subclass: the CLI flags come from its fields), its `make_update(cfg, mesh)`, the metrics its
CSV and progress line show and its plot. The loop itself is the same: resume or start fresh
(or from `--init-from` parameters), one jitted call of updates, the pool refresh, CSV rows,
the progress line with ETA, periodic checkpoints, SIGINT / SIGTERM (train/run_folder.py).
A checkpoint holds the whole runner, so a resumed run is the uninterrupted one bit for bit
(docs/DESIGN.md, "What a checkpoint holds").
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from train import checkpoint as ckpt
from train import cli, distributed
from train.network import NetworkConfig, add_core, add_target_channel, init_params, rescale_view, widen_frames
from train.ppo_config import HYPER_FIELDS, PPOConfig, read_hparams
from train.ppo_update import PPOFunctions, Runner, make_mesh, runner_state, with_runner_state
from train.run_folder import EXIT_DIVERGED, EXIT_USAGE, HostLoop, RunFolder, TrainingDiverged


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What a trainer driven by this loop brings; see the module docstring."""

    name: str  # the key of its config in checkpoints and config.json ("ppo", "imitate")
    script: str  # its CLI, for messages ("train/ppo.py")
    description: str
    config_cls: type  # PPOConfig or a subclass
    make_update: Callable  # (cfg, mesh) -> PPOFunctions
    csv_fields: tuple  # the CSV's columns, after update, env_steps, wall_s, steps_per_s
    loss_keys: tuple  # metrics that must stay finite
    progress: Callable  # (metrics, i) -> the algorithm's part of the progress line
    plot: Callable  # (csv_path, png_path, title) -> None

    @property
    def columns(self) -> tuple:
        return ("update", "env_steps", "wall_s", "steps_per_s") + self.csv_fields


def _check_finite(algo: Algorithm, metrics: dict, first_update: int, cfg: PPOConfig):
    bad = ~np.all([np.isfinite(metrics[k]) for k in algo.loss_keys], axis=0)
    if bad.any():
        i = int(np.argmax(bad))
        u = first_update + i + 1
        values = ", ".join(f"{k}={metrics[k][i]:.4g}" for k in algo.loss_keys)
        raise TrainingDiverged(
            f"non-finite loss in update {u} (env steps {(u - 1) * cfg.batch_size:,}-{u * cfg.batch_size:,}): "
            f"{values}; stopped, the last checkpoint is kept"
        )


def _progress_line(algo: Algorithm, cfg, m, i, env_steps, loop: HostLoop) -> str:
    sps = loop.rate
    return (
        f"[{cfg.task}] update {int(m['update'][i])}/{cfg.num_updates} steps {env_steps:,} "
        f"({100 * env_steps / (cfg.num_updates * cfg.batch_size):.1f}%) "
        f"{'compiling' if sps is None else f'{sps:,.0f} steps/s {loop.eta(cfg.batch_size)}'} | "
        f"return100 {m['mean_return'][i]:.3f} success100 {m['success'][i]:.2f} len {m['mean_length'][i]:.1f} | "
        f"{algo.progress(m, i)} lr {m['lr'][i]:.2e}"
    )


def _save(algo: Algorithm, out: Path, cfg: PPOConfig, runner: Runner, wall_s: float):
    update = int(runner.update)
    meta = dict(
        update=update, wall_s=wall_s, key=np.asarray(jax.random.key_data(runner.key)).tolist(),
        jax_version=jax.__version__,
    )  # fmt: skip
    config = {"network": cfg.network.to_dict(), algo.name: cfg.to_dict(), "task": cfg.task}
    ckpt.save(out / ckpt.CKPT_DIR, update * cfg.batch_size, runner.params, config, meta, opt_state=runner.opt_state,
              run_state=runner_state(runner))  # fmt: skip


def _run_state_like(fns: PPOFunctions, template: Runner):
    """The run state's ShapeDtypeStructs with the shardings the loop runs it under (env-axis
    leaves split over the mesh), so a restore puts every shard straight on its device."""
    shapes = jax.eval_shape(runner_state, template)
    shardings = runner_state(fns.shardings(template))
    return jax.tree.map(lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), shapes, shardings)


def _resume(cfg: PPOConfig, fns: PPOFunctions, folder: RunFolder, log) -> tuple[Runner, int, float]:
    """The runner of the newest valid checkpoint. With its run state (envs, pool, key, episode
    statistics) the run continues exactly as if never stopped; a checkpoint saved before run
    states existed restarts the envs on fresh layouts."""
    params_like, opt_like = fns.abstract_state()
    template = fns.abstract_runner()
    restored = ckpt.load(folder.resume_step(), params_like=params_like, opt_state_like=opt_like,
                         run_state_like=_run_state_like(fns, template))  # fmt: skip
    start_update, wall0 = int(restored.meta["update"]), float(restored.meta.get("wall_s", 0.0))
    folder.cut_csv("curve.csv", "env_steps", int(restored.meta["env_steps"]))
    if restored.run_state is not None:
        runner = with_runner_state(template, restored.run_state).replace(params=restored.params, opt_state=restored.opt_state)
        runner = fns.with_pool_history(runner)
    else:
        log(f"[{cfg.task}] {restored.path} holds no run state (saved before exact resume): the envs restart on fresh layouts")
        key = jax.random.wrap_key_data(jnp.asarray(restored.meta["key"], jnp.uint32))
        runner = fns.init_runner(jax.random.fold_in(key, start_update), restored.params, restored.opt_state, start_update)
        runner = runner.replace(key=key)
    log(f"[{cfg.task}] resumed from {restored.path} at update {start_update} ({restored.meta['env_steps']:,} env steps)")
    return runner, start_update, wall0


def _init_params_from(path, network: NetworkConfig, key: jax.Array | None = None):
    """(checkpoint, parameters) of `--init-from`: its network must be this run's, or this run's with a
    shorter frame stack (widened with zero weights on the added frames), another `view_scale` (its first
    kernel rescaled), another `mission_gru` (the same parameters) or no recurrent core (one added, with
    zero weights into the heads) or no target channel (one added, with zero weights): either way it starts acting
    as it did."""
    peek = ckpt.load(path)
    try:
        source_network = NetworkConfig.from_dict(peek.config["network"])
    except (KeyError, TypeError, ValueError) as e:
        raise ckpt.CheckpointError(f"--init-from {peek.path}: unreadable network config ({e})") from None
    narrower = source_network.frames > network.frames
    adds_core = network.core and not source_network.core
    adds_target = network.target_channel and not source_network.target_channel
    if narrower or dataclasses.replace(
        source_network, frames=network.frames, view_scale=network.view_scale, mission_gru=network.mission_gru,
        core=network.core if adds_core else source_network.core, target_channel=network.target_channel or
        source_network.target_channel,
    ) != network:  # fmt: skip
        why = f" (frames {source_network.frames}, this run {network.frames}: a stack can only be widened)" if narrower else ""
        raise ckpt.CheckpointError(f"--init-from {peek.path}: its network config differs from this run's{why}")
    like = jax.eval_shape(lambda k: init_params(k, source_network)[1], jax.random.key(0))
    source = ckpt.load(peek.path, params_like=like)
    params = widen_frames(source.params, source_network.frames, network.frames)
    if adds_core:
        params = add_core(params, network, jax.random.key(0) if key is None else key)
    try:
        if source_network.target_channel and source_network.view_scale != network.view_scale:
            raise ValueError("a network with a target channel cannot be converted to another view scale")
        params = rescale_view(params, source_network.view_scale, network.view_scale)
    except ValueError as e:  # e.g. from colour-onehot, which has no exact conversion
        raise ckpt.CheckpointError(f"--init-from {peek.path}: {e}") from None
    return source, add_target_channel(params, network.frames) if adds_target else params


def _start(cfg: PPOConfig, fns: PPOFunctions, folder: RunFolder, resume: bool, init_from, log):
    """-> (runner, first update, wall seconds before this call): restored, fine-tuned or fresh."""
    key = jax.random.key(cfg.seed)
    if resume:
        return _resume(cfg, fns, folder, log)
    folder.start_fresh(csv_names=("curve.csv",))
    params = None
    if init_from is not None:
        source, params = _init_params_from(init_from, cfg.network, jax.random.fold_in(key, 1))
        log(f"[{cfg.task}] initialised from {source.path} "
            f"({source.meta['env_steps']:,} env steps of {ckpt.trained_task(source.config)})")  # fmt: skip
    return fns.init_runner(key, params), 0, 0.0


def train(
    algo: Algorithm,
    cfg: PPOConfig,
    out: str | os.PathLike,
    resume: bool = False,
    init_from: str | None = None,
    num_devices: int | None = None,
    updates_per_call: int = 1,
    ckpt_minutes: float = 5.0,
    log_seconds: float = 10.0,
    time_limit_s: float | None = None,
    stop_after_updates: int | None = None,
    tensorboard: bool = False,
    log=print,
) -> dict:
    """Run (or continue) a training run writing into `out`; returns the last metrics (with
    `stopped`: None, "time limit", "SIGINT" or "SIGTERM", and `exit_code`).

    `time_limit_s` / `stop_after_updates` end this call early (with a checkpoint) so that a
    later `resume=True` call continues the run. With several processes (train/distributed.py)
    every process runs this loop; only process 0 logs and writes the CSV and plot.
    `tensorboard` also writes the CSV's rows to `out/tb/` (tensorboardX)."""
    lead = distributed.is_main()
    log = log if lead else (lambda *_: None)
    mesh = make_mesh(num_devices)
    n_dev = mesh.devices.size
    if cfg.network.core and (cfg.num_envs // cfg.num_minibatches) % n_dev:
        raise ValueError(f"a recurrent core's minibatch of {cfg.num_envs // cfg.num_minibatches} envs must divide "
                         f"over {n_dev} devices")  # fmt: skip
    if cfg.num_envs % n_dev or cfg.minibatch_size % n_dev:
        raise ValueError(f"num_envs ({cfg.num_envs}) and the minibatch ({cfg.minibatch_size}) must divide over {n_dev} devices")
    if updates_per_call < 1:
        raise ValueError(f"updates_per_call must be positive, got {updates_per_call}")
    folder = RunFolder(out, f"[{cfg.task}]", lead, log, tensorboard=tensorboard)
    folder.check_writable()
    fns = algo.make_update(cfg, mesh)
    runner, start_update, wall0 = _start(cfg, fns, folder, resume, init_from, log)
    folder.write_config({algo.name: cfg.to_dict(), "init_from": init_from, "devices": n_dev,
                         "processes": jax.process_count()})  # fmt: skip
    runner = distributed.put(runner, fns.shardings(runner))
    log(
        f"[{cfg.task}] {cfg.num_updates} updates x {cfg.batch_size:,} samples ({cfg.num_envs} envs x {cfg.num_steps} steps), "
        f"{cfg.num_epochs} epochs x {cfg.num_minibatches} minibatches of {cfg.minibatch_size}, {n_dev} device(s), out {out}"
    )
    stop_at = cfg.num_updates if stop_after_updates is None else min(cfg.num_updates, start_update + stop_after_updates)
    loop = HostLoop(f"[{cfg.task}]", stop_at, start_update, time_limit_s, ckpt_minutes, log_seconds, log)
    curve = folder.csv("curve.csv", algo.columns, step="env_steps")
    last_metrics: dict = {}
    try:
        with loop:
            while loop.running():
                runner, last_metrics = _train_call(algo, cfg, fns, runner, loop, curve, wall0, updates_per_call)
                if loop.checkpoint_due():
                    _save(algo, folder.out, cfg, runner, wall0 + loop.elapsed_s)
                    if lead and loop.plot_due():
                        algo.plot(curve.path, folder.out / "curve.png", cfg.task)
    finally:
        folder.close()
    wall = wall0 + loop.elapsed_s
    if loop.final_save_due(start_update) or (not resume and loop.saved_at is None):
        _save(algo, folder.out, cfg, runner, wall)
    if lead:
        algo.plot(curve.path, folder.out / "curve.png", cfg.task)
    rate = loop.rate
    last_metrics.update(env_steps=loop.done * cfg.batch_size, wall_s=wall, steps_per_s=rate or float("nan"),
                        stopped=loop.stop_reason, exit_code=loop.exit_code)  # fmt: skip
    status = "done" if loop.done >= cfg.num_updates else f"stopped at update {loop.done}/{cfg.num_updates} (--resume continues)"
    log(f"[{cfg.task}] {status}: {loop.done * cfg.batch_size:,} env steps, {wall:.0f} s in all; "
        f"checkpoint {folder.out / ckpt.CKPT_DIR}")  # fmt: skip
    return last_metrics


def _train_call(algo: Algorithm, cfg: PPOConfig, fns: PPOFunctions, runner: Runner, loop: HostLoop, curve,
                wall0: float, per_call: int):  # fmt: skip
    """One jitted call of up to `per_call` updates, then the pool refreshes, the CSV rows and the
    progress line -> (runner, the last update's metrics)."""
    n = min(per_call, loop.total - loop.done)
    t0 = time.perf_counter()
    runner, metrics = fns.run_updates(runner, n)
    for _ in range(n):
        runner = fns.refresh_runner(runner)
    metrics = distributed.fetch(metrics)
    dt = time.perf_counter() - t0
    _check_finite(algo, metrics, loop.done, cfg)
    first = loop.done
    loop.advance(n, n * cfg.batch_size, dt)
    sps = loop.rate if loop.rate is not None else n * cfg.batch_size / dt
    metrics["update"] = np.arange(first + 1, first + n + 1)
    rows = []
    for i in range(n):
        u = first + i + 1
        row = {k: float(metrics[k][i]) for k in algo.csv_fields if k in metrics}
        row.update(update=u, env_steps=u * cfg.batch_size, wall_s=round(wall0 + loop.elapsed_s, 2), steps_per_s=round(sps))
        rows.append(row)
    curve.write(*rows)
    if loop.log_due():
        loop.log(_progress_line(algo, cfg, metrics, n - 1, loop.done * cfg.batch_size, loop))
    return runner, {k: float(v[-1]) for k, v in metrics.items()}



def parse_args(algo: Algorithm, argv=None) -> tuple[argparse.Namespace, list[cli.Flag]]:
    p = argparse.ArgumentParser(prog=algo.script, description=algo.description)
    flags = cli.add_config_flags(p, algo.config_cls, required=("task",), title=f"run config ({algo.config_cls.__name__})")
    g = p.add_argument_group("run")
    g.add_argument("--hparams", default=None, metavar="JSON",
                   help=f"a JSON object of hyperparameters over the flags, e.g. train/pbt.py's best_hparams.json; "
                        f"keys: {', '.join(HYPER_FIELDS)}")  # fmt: skip
    g.add_argument("--init-from", default=None, metavar="CKPT", help="start from these parameters (fine-tuning)")
    g.add_argument("--out", default=None, help="run directory (default: runs/<task>-s<seed>)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint with its saved config; of the config "
                        "flags only --steps may change it (a longer run: the lr schedule is recomputed over the new total)")
    g.add_argument("--devices", type=int, default=None, help="data-parallel over the first N devices (default: all)")
    g.add_argument("--updates-per-call", type=int, default=1, help="updates per jitted call (default: 1)")
    g.add_argument("--ckpt-minutes", type=float, default=5.0, help="minutes between checkpoints (default: 5)")
    g.add_argument("--log-seconds", type=float, default=10.0, help="seconds between progress lines (default: 10)")
    g.add_argument("--tensorboard", action="store_true", help="also write the CSV's scalars to <out>/tb/ (the tb extra)")
    g.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                   help="checkpoint and stop after this long (continue later with --resume)")
    distributed.add_cli_args(p)
    return p.parse_args(argv), flags


def config_from_args(algo: Algorithm, args: argparse.Namespace, flags: list[cli.Flag]) -> PPOConfig:
    """The flags over the defaults, then --hparams; a --pool-size below the default refresh caps it."""
    overrides = {} if args.hparams is None else read_hparams(args.hparams)
    base = algo.config_cls()
    if args.cfg__pool_size is not None and args.cfg__pool_refresh is None:
        base = base.replace(pool_size=args.cfg__pool_size, pool_refresh=min(base.pool_refresh, args.cfg__pool_size))
    return cli.config_from_flags(algo.config_cls, args, flags, base=base, **overrides)


def resumed_config(algo: Algorithm, args: argparse.Namespace, flags: list[cli.Flag], out: Path) -> PPOConfig:
    """The saved run's config for --resume; only --steps may change it, other differing flags are an error."""
    saved = ckpt.load(ckpt.resume_step_dir(out)).config
    if algo.name not in saved:
        raise ValueError(f"--resume: {out} is not a {algo.script} run (its checkpoint has no {algo.name!r} config)")
    cfg = algo.config_cls.from_dict(saved[algo.name])
    if cfg.task != args.cfg__task:
        raise ValueError(f"--resume: {out} is a {cfg.task!r} run, not {args.cfg__task!r}")
    changed = cli.conflicts(args, flags, cfg, allowed=("task", "total_steps"))
    if changed or args.hparams or args.init_from:
        extra = (["--hparams"] if args.hparams else []) + (["--init-from"] if args.init_from else [])
        raise ValueError(f"--resume continues {out} with its saved config; these flags would change it: "
                         f"{', '.join(changed + extra)} (only --steps may change)")  # fmt: skip
    return cfg if args.cfg__total_steps is None else cfg.replace(total_steps=args.cfg__total_steps)


def main(algo: Algorithm, argv=None) -> int:
    """Exit codes: 0 done or stopped by --time-limit, 1 diverged, 2 bad input, 130 / 143 stopped by SIGINT / SIGTERM."""
    args, flags = parse_args(algo, argv)
    seed = PPOConfig.seed if args.cfg__seed is None else args.cfg__seed
    prefix = "" if algo.name == "ppo" else f"{algo.name}-"
    out = Path(args.out or f"runs/{prefix}{args.cfg__task}-s{seed}")
    try:
        distributed.initialize_from_args(args)
        cfg = resumed_config(algo, args, flags, out) if args.resume else config_from_args(algo, args, flags)
        result = train(
            algo, cfg, out, resume=args.resume, init_from=args.init_from, num_devices=args.devices,
            updates_per_call=args.updates_per_call, ckpt_minutes=args.ckpt_minutes, log_seconds=args.log_seconds,
            time_limit_s=None if args.time_limit is None else 60 * args.time_limit, tensorboard=args.tensorboard,
        )  # fmt: skip
    except (ckpt.CheckpointError, TrainingDiverged, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED if isinstance(e, TrainingDiverged) else EXIT_USAGE
    if result["exit_code"]:
        print(f"stopped by {result['stopped']}; continue with: python {algo.script} --task {cfg.task} --out {out} "
              "--resume", file=sys.stderr)  # fmt: skip
    return result["exit_code"]


