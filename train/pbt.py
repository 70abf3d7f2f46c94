"""Population-based training of PPO agents in one jitted program.

    python train/pbt.py --task goto_goal --population 8 --steps 16000000
    python train/pbt.py --task pickup --population 4 --proposal pb2
    python train/ppo.py --task goto_goal --hparams runs/pbt-goto_goal/best_hparams.json   # retrain with the result

P agents, each a whole PPO run with its own envs, parameters, optimiser state and
hyperparameters, train together: train/ppo_update.py's update vmapped over the agent axis,
the agents sharded over a 1-D mesh of all devices. `--steps` counts env steps summed over the
population. Every `--interval` updates the bottom quarter copies the top quarter (exploit) and
perturbs (`--proposal pbt`) or GP-UCB-proposes (`pb2`) its hyperparameters (explore):
train/pbt_search.py, and docs/DESIGN.md, "Population-based training", for the reasons.

Output in --out: curve.csv (per update: every agent's mean return), population.csv (per
interval and agent: score, donor, hyperparameters for the next interval), population.png,
best_hparams.json, best/ (the best agent as a plain checkpoint for train/evaluate.py and
`ppo.py --init-from`), and ckpt/ for `--resume`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import os
import shutil
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python train/pbt.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from train import checkpoint as ckpt
from train import cli, curves, distributed
from train.cli import config_field
from train.pbt_search import (  # noqa: F401  (re-exported: the search's names are part of this module's API)
    CONTINUOUS, SEARCH_SPACE, Choice, Range, _dtype, _exploit_explore, _from_unit, _unit, copy_agents, gated_scores,
    initial_hparams, pb2_propose, perturb, sample_hparams, select_donors,
)  # fmt: skip
from train.ppo_config import HYPER_FIELDS, Hyperparams, PPOConfig
from train.ppo_update import Runner, make_mesh, make_update, runner_state, with_runner_state
from train.run_folder import EXIT_DIVERGED, EXIT_USAGE, HostLoop, RunFolder, TrainingDiverged


@dataclasses.dataclass(frozen=True)
class PBTConfig:
    """One population run; `ppo` is every agent's config (its total_steps is per agent)."""

    ppo: PPOConfig
    population: int = config_field(8, "agents")
    interval: int = config_field(20, "updates between exploit/explore rounds")
    replace_fraction: float = config_field(0.25, "share of the agents replaced in each round")
    resample_p: float = config_field(0.25, "probability that explore redraws a copied value from the space")
    proposal: str = config_field("pbt", "explore rule", choices=("pbt", "pb2"))

    def __post_init__(self):
        if self.population < 1:
            raise ValueError(f"a population needs at least 1 agent, got {self.population}")
        if self.proposal not in ("pbt", "pb2"):
            raise ValueError(f"unknown proposal {self.proposal!r}; choose pbt or pb2")
        if self.interval <= 0:
            raise ValueError(f"interval must be positive, got {self.interval}")
        if not 0 < self.replace_fraction <= 0.5:
            raise ValueError(f"replace_fraction must be in (0, 0.5], got {self.replace_fraction}")

    @property
    def num_replaced(self) -> int:
        return max(1, int(self.population * self.replace_fraction))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["ppo"] = self.ppo.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PBTConfig:
        return cls(**dict(d, ppo=PPOConfig.from_dict(d["ppo"])))


class Population:
    """The jitted pieces of a population run for one config and mesh."""

    def __init__(self, cfg: PBTConfig, mesh: Mesh):
        self.cfg, self.mesh = cfg, mesh
        if cfg.population % mesh.devices.size:
            raise ValueError(
                f"the population ({cfg.population}) must divide over the {mesh.devices.size} devices; "
                f"choose another --population or --devices"
            )
        self.fns = fns = make_update(cfg.ppo, None)  # one agent's functions; the mesh shards agents
        self.agent_axis = NamedSharding(mesh, P("data"))

        def step(runners, hps):
            runners, metrics = jax.vmap(fns.update)(runners, hps)
            key, pool = jax.vmap(fns.refresh)(runners.key, runners.pool)
            return runners.replace(key=key, pool=pool), metrics

        sh = self.agent_axis
        self.step = jax.jit(step, donate_argnums=0, in_shardings=(sh, sh), out_shardings=(sh, sh))
        exploit_explore = functools.partial(_exploit_explore, num_replaced=cfg.num_replaced, resample_p=cfg.resample_p)
        self.exploit_explore = jax.jit(exploit_explore, in_shardings=(None, sh, sh, None), out_shardings=(sh, sh, None, None))

    def init_runners(self, key, params=None, opt_state=None, update=0) -> Runner:
        """Each agent's runner (own keys, envs and layout pool), stacked on a leading agent axis."""
        keys = jax.random.split(key, self.cfg.population)
        agents = [
            self.fns.init_runner(
                keys[i],
                None if params is None else jax.tree.map(lambda x: x[i], params),
                None if opt_state is None else jax.tree.map(lambda x: x[i], opt_state),
                update,
            )
            for i in range(self.cfg.population)
        ]
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *agents)
        return distributed.put(stacked, self.agent_axis)

    def run_state_like(self):
        """The stacked runners' run state (`runner_state`) as ShapeDtypeStructs split over the agent
        mesh: what a checkpoint's run_state restores into (traced, no layouts generated)."""
        template = jax.eval_shape(self.init_runners, jax.random.key(0))
        shapes = jax.eval_shape(runner_state, template)
        return template, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.agent_axis), shapes)

    def abstract_state(self):
        params, opt_state = self.fns.abstract_state()
        stack = lambda s: jax.ShapeDtypeStruct((self.cfg.population,) + s.shape, s.dtype)  # noqa: E731
        return jax.tree.map(stack, params), jax.tree.map(stack, opt_state)


def _hp_rows(hps: dict, i: int) -> dict:
    return {name: (bool(hps[name][i]) if name == "normalize_advantage" else float(hps[name][i])) for name in HYPER_FIELDS}


POP_FIELDS = ("interval", "update", "agent_env_steps", "agent", "score", "start_score", "donor") + HYPER_FIELDS


def plot_population(out: Path, population: int):
    """population.png: every agent's mean return, and the trajectory of every continuous hyperparameter."""
    col = curves.read_columns(out / "curve.csv")
    rows = list(csv.DictReader(open(out / "population.csv", newline=""))) if (out / "population.csv").exists() else []
    if col is None or not rows:
        return
    fig, axes = curves.new_figure(4, (18, 10), nrows=3)
    axes = axes.reshape(-1)
    steps = col["agent_env_steps"]
    for a in range(population):
        axes[0].plot(steps, 100 * col[f"return_{a}"], lw=0.8, label=f"agent {a}")
    axes[0].set_title("mean reward x100 (last 100 episodes)")
    axes[0].set_ylim(0, 100)
    if population <= 8:
        axes[0].legend(fontsize=7)
    for ax, name in zip(axes[1:], CONTINUOUS + ("clip_eps", "normalize_advantage")):
        for a in range(population):
            mine = [r for r in rows if int(r["agent"]) == a]
            value = [float(r[name] == "True") if name == "normalize_advantage" else float(r[name]) for r in mine]
            ax.step([float(r["agent_env_steps"]) for r in mine], value, where="post", lw=0.8)
        if isinstance(SEARCH_SPACE[name], Range) and SEARCH_SPACE[name].log:
            ax.set_yscale("log")
        ax.set_title(name)
    for ax in axes:
        ax.set_xlabel("env steps per agent")
        ax.grid(alpha=0.3)
    for ax in axes[1 + len(CONTINUOUS) + 2 :]:
        ax.axis("off")
    curves.save_png(fig, out / "population.png")


@dataclasses.dataclass
class Search:
    """The population's host-side search state: hyperparameters (on the agent mesh), scores,
    PB2's history and the PRNGs; everything a checkpoint's meta data must hold to resume."""

    hps: Hyperparams
    scores: np.ndarray
    start_scores: np.ndarray
    history: list
    key: jax.Array
    rng: np.random.Generator

    def hp_host(self) -> dict:
        return distributed.fetch(self.hps.to_dict())

    def meta(self, update: int, wall_s: float) -> dict:
        return dict(update=update, wall_s=wall_s, key=np.asarray(jax.random.key_data(self.key)).tolist(),
                    hparams={n: v.tolist() for n, v in self.hp_host().items()},
                    start_scores=self.start_scores.tolist(), scores=self.scores.tolist(), history=self.history,
                    rng_state=self.rng.bit_generator.state)  # fmt: skip


def restored_rng(meta: dict, seed: int, update: int) -> np.random.Generator:
    """PB2's generator as saved; a checkpoint from before it was saved re-seeds from (seed, update)."""
    rng = np.random.default_rng([seed, update])
    if "rng_state" in meta:
        rng.bit_generator.state = meta["rng_state"]
    return rng


class PopulationRun:
    """One population run's host loop: the population, its search state, its folder and CSVs."""

    def __init__(self, cfg: PBTConfig, out, resume: bool, num_devices: int | None, log, tensorboard: bool = False):
        self.cfg, self.lead = cfg, distributed.is_main()
        self.say = log if self.lead else (lambda *_: None)
        self.tag = f"[pbt {cfg.ppo.task}]"
        self.folder = RunFolder(out, self.tag, self.lead, self.say, tensorboard=tensorboard)
        self.folder.check_writable()
        self.pop = Population(cfg, make_mesh(num_devices))
        self.start_update, self.wall0 = self._start(resume)
        self.folder.write_config(dict(pbt=self.cfg.to_dict(), devices=self.pop.mesh.devices.size,
                                      processes=jax.process_count()))  # fmt: skip
        n = cfg.population
        curve_fields = ["update", "agent_env_steps", "total_env_steps", "wall_s", "steps_per_s"]
        self.curve = self.folder.csv("curve.csv", curve_fields + [f"return_{a}" for a in range(n)], step="update")
        self.population_csv = self.folder.csv("population.csv", POP_FIELDS, step="update", series="agent")
        if self.start_update == 0:
            self.write_population(0, 0, np.zeros(n), np.full(n, -1))

    def _start(self, resume: bool) -> tuple[int, float]:
        cfg, n = self.cfg, self.cfg.population
        key = jax.random.key(cfg.ppo.seed)
        if resume:
            params_like, opt_like = self.pop.abstract_state()
            template, run_like = self.pop.run_state_like()
            restored = ckpt.load(self.folder.resume_step(), params_like=params_like, opt_state_like=opt_like,
                                 run_state_like=run_like)  # fmt: skip
            meta, update = restored.meta, int(restored.meta["update"])
            key = jax.random.wrap_key_data(jnp.asarray(meta["key"], jnp.uint32))
            hps = Hyperparams(**{name: jnp.asarray(meta["hparams"][name], _dtype(name)) for name in HYPER_FIELDS})
            self.search = Search(distributed.put(hps, self.pop.agent_axis), np.asarray(meta["scores"]),
                                 np.asarray(meta["start_scores"]), meta["history"], key,
                                 restored_rng(meta, cfg.ppo.seed, update))  # fmt: skip
            if restored.run_state is not None:  # envs, pools, keys and episode buffers as saved: the run goes on exactly
                runners = with_runner_state(template, restored.run_state)
                runners = runners.replace(params=restored.params, opt_state=restored.opt_state)
                self.runners = distributed.put(runners, self.pop.agent_axis)
            else:
                self.say(f"{self.tag} {restored.path} holds no run state (saved before exact resume): "
                         "the envs restart on fresh layouts")  # fmt: skip
                self.runners = self.pop.init_runners(jax.random.fold_in(key, update), restored.params, restored.opt_state, update)
            for name in ("curve.csv", "population.csv"):
                self.folder.cut_csv(name, "update", update)
            self.say(f"{self.tag} resumed from {restored.path} at update {update}")
            return update, float(meta["wall_s"])
        self.folder.start_fresh(csv_names=("curve.csv", "population.csv"))
        key, k_hp, k_init = jax.random.split(key, 3)
        hps = distributed.put(initial_hparams(k_hp, n, cfg.ppo), self.pop.agent_axis)
        self.search = Search(hps, np.zeros(n), np.zeros(n), [], key, np.random.default_rng(cfg.ppo.seed))
        self.runners = self.pop.init_runners(k_init)
        return 0, 0.0

    def write_population(self, interval: int, update: int, scores, donors):
        s, hp_host, batch = self.search, self.search.hp_host(), self.cfg.ppo.batch_size
        self.population_csv.write(*(
            dict(interval=interval, update=update, agent_env_steps=update * batch, agent=a, score=float(scores[a]),
                 start_score=float(s.start_scores[a]), donor=int(donors[a]), **_hp_rows(hp_host, a))
            for a in range(self.cfg.population)
        ))  # fmt: skip

    def save(self, update: int, wall_s: float):
        cfg = self.cfg
        config = dict(network=cfg.ppo.network.to_dict(), ppo=cfg.ppo.to_dict(), pbt=cfg.to_dict(), task=cfg.ppo.task)
        ckpt.save(self.folder.out / ckpt.CKPT_DIR, update * cfg.ppo.batch_size * cfg.population, self.runners.params,
                  config, self.search.meta(update, wall_s), opt_state=self.runners.opt_state,
                  run_state=runner_state(self.runners))  # fmt: skip

    def step(self, loop: HostLoop):
        """One update of every agent, its scores and CSV row, and the exploit/explore round when one is due."""
        cfg, s, batch, n = self.cfg, self.search, self.cfg.ppo.batch_size, self.cfg.population
        t0 = time.perf_counter()
        self.runners, metrics = self.pop.step(self.runners, s.hps)
        *recent, loss = distributed.fetch((self.runners.recent_return, self.runners.recent_count, metrics["total_loss"]))
        dt = time.perf_counter() - t0
        loop.advance(1, batch * n, dt)
        update = loop.done
        s.scores = gated_scores(*recent, s.start_scores)
        if not np.all(np.isfinite(loss)):
            bad = np.flatnonzero(~np.isfinite(loss)).tolist()
            raise TrainingDiverged(f"non-finite loss in update {update} for agents {bad}; stopped, the last checkpoint is kept")
        self.curve.write(dict(update=update, agent_env_steps=update * batch, total_env_steps=update * batch * n,
                              wall_s=round(self.wall0 + loop.elapsed_s, 2), steps_per_s=round(loop.rate or batch * n / dt),
                              **{f"return_{a}": float(s.scores[a]) for a in range(n)}))  # fmt: skip
        # no round in the last interval: the hyperparameters reported for the best agent are the ones it trained with
        if update % cfg.interval == 0 and update + cfg.interval <= cfg.ppo.num_updates:
            self.exploit_explore(update)

    def exploit_explore(self, update: int):
        cfg, s, batch = self.cfg, self.search, self.cfg.ppo.batch_size
        hp_before = s.hp_host()
        s.history.extend(dict(t=update * batch, hp=_hp_rows(hp_before, a), gain=float(s.scores[a] - s.start_scores[a]))
                         for a in range(cfg.population))  # fmt: skip
        s.key, k_round = jax.random.split(s.key)
        self.runners, s.hps, source, replaced = self.pop.exploit_explore(
            k_round, self.runners, s.hps, jnp.asarray(s.scores, jnp.float32)
        )
        source, replaced = distributed.fetch((source, replaced))
        if cfg.proposal == "pb2" and update // cfg.interval >= 2:
            hp_host = {name: v.copy() for name, v in s.hp_host().items()}
            for a, pick in zip(np.flatnonzero(replaced), pb2_propose(s.history, update * batch, int(replaced.sum()), s.rng)):
                for name, v in pick.items():
                    hp_host[name][a] = v
            hps = Hyperparams(**{name: jnp.asarray(hp_host[name], _dtype(name)) for name in HYPER_FIELDS})
            s.hps = distributed.put(hps, self.pop.agent_axis)
        s.start_scores = np.where(replaced, s.scores[source], s.scores)
        self.write_population(update // cfg.interval, update, s.scores, np.where(replaced, source, -1))
        self.say(f"{self.tag} exploit at update {update}: agents {np.flatnonzero(replaced).tolist()} "
                 f"copy {source[replaced].tolist()}")  # fmt: skip

    def export_best(self, update: int, wall: float) -> dict:
        """best_hparams.json and best/ (the best agent as a plain checkpoint) -> the run's summary."""
        cfg, s, out = self.cfg, self.search, self.folder.out
        best = int(np.argmax(s.scores))
        best_hp = _hp_rows(s.hp_host(), best)
        best_params = jax.tree.map(lambda x: x[best], distributed.fetch(self.runners.params))
        best_cfg, best_dir, batch = cfg.ppo.replace(**best_hp), out / "best", cfg.ppo.batch_size
        if self.lead:
            plot_population(out, cfg.population)
            (out / "best_hparams.json").write_text(json.dumps(best_hp, indent=2))
            if ckpt.latest_step_dir(best_dir) is not None:
                shutil.rmtree(best_dir)
        # every process takes part in the save (orbax); the parameters are host copies, identical everywhere
        ckpt.save(best_dir / ckpt.CKPT_DIR, update * batch, best_params,
                  dict(network=cfg.ppo.network.to_dict(), ppo=best_cfg.to_dict(), task=cfg.ppo.task),
                  dict(update=update, wall_s=wall, pbt_agent=best, pbt_run=str(out),
                       total_env_steps=update * batch * cfg.population),
                  max_to_keep=1)  # fmt: skip
        return dict(best_agent=best, best_score=float(s.scores[best]), hparams=best_hp, update=update, wall_s=wall)


def train_population(
    cfg: PBTConfig,
    out: str | os.PathLike,
    resume: bool = False,
    num_devices: int | None = None,
    ckpt_minutes: float = 5.0,
    log_seconds: float = 10.0,
    time_limit_s: float | None = None,
    tensorboard: bool = False,
    log=print,
) -> dict:
    """Run (or continue) a population run in `out`; returns the best agent's summary (with
    `stopped` and `exit_code` as train/ppo.py's `train`; `tensorboard`: the CSVs' rows also in `out/tb/`)."""
    run = PopulationRun(cfg, out, resume, num_devices, log, tensorboard)
    n, batch, num_updates = cfg.population, cfg.ppo.batch_size, cfg.ppo.num_updates
    run.say(f"{run.tag} {n} agents x {num_updates} updates x {batch:,} samples, exploit every {cfg.interval} "
            f"updates ({cfg.proposal}), {run.pop.mesh.devices.size} device(s) in {jax.process_count()} process(es), "
            f"out {out}")  # fmt: skip
    loop = HostLoop(run.tag, num_updates, run.start_update, time_limit_s, ckpt_minutes, log_seconds, run.say)
    try:
        with loop:
            while loop.running():
                run.step(loop)
                if loop.log_due():
                    scores, best = run.search.scores, int(np.argmax(run.search.scores))
                    run.say(f"{run.tag} update {loop.done}/{num_updates} env steps {loop.done * batch * n:,} "
                            f"{loop.rate or 0:,.0f} steps/s {loop.eta(batch * n)} | return100 best {scores[best]:.3f} "
                            f"(agent {best}) mean {scores.mean():.3f}")  # fmt: skip
                if loop.checkpoint_due():
                    run.save(loop.done, run.wall0 + loop.elapsed_s)
                    if run.lead and loop.plot_due():
                        plot_population(run.folder.out, n)
    finally:
        run.folder.close()
    wall = run.wall0 + loop.elapsed_s
    if loop.final_save_due(run.start_update):
        run.save(loop.done, wall)
    summary = run.export_best(loop.done, wall)
    status = "done" if loop.done >= num_updates else "stopped (--resume continues)"
    run.say(f"{run.tag} {status} at update {loop.done}: {loop.done * batch * n:,} env steps in {wall:.0f} s; "
            f"best agent {summary['best_agent']} return100 {summary['best_score']:.3f}; {run.folder.out / 'best'}, "
            f"{run.folder.out / 'best_hparams.json'}")  # fmt: skip
    return dict(summary, steps_per_s=loop.rate or float("nan"), stopped=loop.stop_reason, exit_code=loop.exit_code)


# --- CLI ----------------------------------------------------------------------------------

AGENT_DEFAULTS = dict(num_envs=256, pool_size=1024, pool_refresh=256)  # per agent: smaller than a single run's


def parse_args(argv=None) -> tuple[argparse.Namespace, list[cli.Flag], list[cli.Flag]]:
    p = argparse.ArgumentParser(prog="train/pbt.py", description="Population-based training of jaxgrid PPO agents.")
    pbt_flags = cli.add_config_flags(p, PBTConfig, exclude=("ppo",), title="population (PBTConfig)")
    agent_flags = cli.add_config_flags(p, PPOConfig, defaults=AGENT_DEFAULTS, exclude=("total_steps",),
                                       required=("task",), title="every agent (PPOConfig)")  # fmt: skip
    g = p.add_argument_group("run")
    g.add_argument("--steps", type=int, default=None, help="env steps summed over the population (default: population x 2M)")
    g.add_argument("--out", default=None, help="run directory (default: runs/pbt-<task>-s<seed>)")
    g.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    g.add_argument("--devices", type=int, default=None, help="shard the agents over the first N devices (default: all)")
    g.add_argument("--ckpt-minutes", type=float, default=5.0, help="minutes between checkpoints (default: 5)")
    g.add_argument("--log-seconds", type=float, default=10.0, help="seconds between progress lines (default: 10)")
    g.add_argument("--time-limit", type=float, default=None, metavar="MINUTES", help="checkpoint and stop after this long")
    g.add_argument("--tensorboard", action="store_true", help="also write the CSVs' scalars to <out>/tb/ (the tb extra)")
    distributed.add_cli_args(p)
    args = p.parse_args(argv)
    return args, pbt_flags, agent_flags


def config_from_args(args, pbt_flags, agent_flags) -> PBTConfig:
    population = args.cfg__population or PBTConfig.population
    if population < 2:  # one agent is a plain run (the throughput benchmark times it as a baseline)
        raise ValueError(f"--population: PBT needs at least 2 agents, got {population}")
    total = args.steps if args.steps is not None else population * 2_000_000
    if total <= 0:
        raise ValueError(f"--steps must be positive, got {total}")
    base = PPOConfig(**AGENT_DEFAULTS)
    if args.cfg__pool_size is not None and args.cfg__pool_refresh is None:
        base = base.replace(pool_size=args.cfg__pool_size, pool_refresh=min(base.pool_refresh, args.cfg__pool_size))
    agent = cli.config_from_flags(PPOConfig, args, agent_flags, base=base, total_steps=max(1, total // population))
    if agent.start_history:  # a population's resume would need each agent's pool history put back (train/ppo.py does)
        raise ValueError("--start-history is not supported by PBT (train/ppo.py and train/imitate.py have it)")
    return cli.config_from_flags(PBTConfig, args, pbt_flags, base=PBTConfig(agent))


def main(argv=None) -> int:
    """Exit codes as train/ppo.py's: 0, 1 diverged, 2 bad input, 130 / 143 stopped by SIGINT / SIGTERM."""
    args, pbt_flags, agent_flags = parse_args(argv)
    seed = PPOConfig.seed if args.cfg__seed is None else args.cfg__seed
    out = Path(args.out or f"runs/pbt-{args.cfg__task}-s{seed}")
    try:
        distributed.initialize_from_args(args)
        if args.resume:
            cfg = PBTConfig.from_dict(ckpt.load(ckpt.resume_step_dir(out)).config["pbt"])
            if cfg.ppo.task != args.cfg__task:
                raise ValueError(f"--resume: {out} is a {cfg.ppo.task!r} run, not {args.cfg__task!r}")
            changed = cli.conflicts(args, pbt_flags, cfg) + cli.conflicts(args, agent_flags, cfg.ppo, allowed=("task",))
            if changed or args.steps is not None:
                raise ValueError(f"--resume continues {out} with its saved config; these flags would change it: "
                                 f"{', '.join(changed + (['--steps'] if args.steps is not None else []))}")  # fmt: skip
        else:
            cfg = config_from_args(args, pbt_flags, agent_flags)
        result = train_population(cfg, out, resume=args.resume, num_devices=args.devices, ckpt_minutes=args.ckpt_minutes,
                                  log_seconds=args.log_seconds,
                                  time_limit_s=None if args.time_limit is None else 60 * args.time_limit,
                                  tensorboard=args.tensorboard)  # fmt: skip
    except (ckpt.CheckpointError, TrainingDiverged, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED if isinstance(e, TrainingDiverged) else EXIT_USAGE
    if result["exit_code"]:
        print(f"stopped by {result['stopped']}; continue with: python train/pbt.py --task {cfg.ppo.task} --out {out} "
              f"--resume", file=sys.stderr)  # fmt: skip
    return result["exit_code"]


if __name__ == "__main__":
    sys.exit(main())
