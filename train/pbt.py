"""Population-based training of PPO agents in one jitted program.

    python train/pbt.py --task goto_goal --population 8 --steps 16000000
    python train/pbt.py --task pickup --population 4 --proposal pb2
    python train/ppo.py --task goto_goal --hparams runs/pbt-goto_goal/best_hparams.json   # retrain with the result

P agents, each a whole PPO run with its own envs, parameters, optimiser state and
hyperparameters, train together: one jitted call applies train/ppo.py's update vmapped
over the agent axis, and the agents are sharded over a 1-D mesh of all devices (of all
processes after `jax.distributed`, see train/distributed.py). `--steps` counts env steps
summed over the population, so a population and a single run compare at equal compute.

Every `--interval` updates each agent is scored by its mean return over its last 100
training episodes (an agent copied less than 100 episodes ago keeps its donor's score), and
- exploit (truncation selection): each agent of the bottom quarter takes the parameters,
  optimiser state and hyperparameters of a random agent of the top quarter;
- explore, `--proposal pbt` (Jaderberg et al. 2017): each copied hyperparameter is
  multiplied by 0.8 or 1.25 and clipped to its range, or with probability 0.25 redrawn from
  the search space (categorical ones only redrawn);
- explore, `--proposal pb2` (Parker-Holder et al. 2020, what the original used through
  Hydra): the copied agents' continuous hyperparameters maximise a GP-UCB acquisition, the
  Gaussian process (scikit-learn) fitted on (time, hyperparameters) -> each agent's change
  of score over each past interval; several picks in one round are kept apart by adding each
  pick to the data at its predicted mean (the "kriging believer"); categorical
  hyperparameters follow the pbt rule.

Search space: the original's (paper Table A1, `SEARCH_SPACE`) for every hyperparameter that
leaves the program's shapes alone. Its minibatch size, rollout length and epoch count would
change array shapes and loop lengths inside the shared program, so they are the same for
the whole population (`--minibatches`, `--num-steps`, `--epochs`). Agent 0 starts from
the defaults (SPEC Part B 4), the others from draws of the space.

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
import math
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

if __package__ in (None, ""):  # `python train/pbt.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

import jaxgrid
from train import checkpoint as ckpt
from train import curves, distributed
from train import ppo
from train.ppo import HYPER_FIELDS, Hyperparams, PPOConfig

# --- the search space (paper Table A1) ----------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Range:
    low: float
    high: float
    log: bool = False


@dataclasses.dataclass(frozen=True)
class Choice:
    values: tuple


SEARCH_SPACE: dict[str, Range | Choice] = {
    "lr_init": Range(1e-6, 1e-2, log=True),
    "lr_final": Range(1e-6, 1e-2, log=True),
    "gamma": Range(0.8, 0.9997),
    "gae_lambda": Range(0.9, 1.0),
    "clip_eps": Choice((0.1, 0.2, 0.3)),
    "clip_vf": Range(0.0, 1.0),
    "normalize_advantage": Choice((True, False)),
    "ent_coef": Range(1e-4, 0.1),
    "vf_coef": Range(0.5, 1.0),
    "max_grad_norm": Range(0.1, 1.0),
}
assert set(SEARCH_SPACE) == set(HYPER_FIELDS)
CONTINUOUS = tuple(name for name, dim in SEARCH_SPACE.items() if isinstance(dim, Range))


def _dtype(name):
    return jnp.bool_ if name == "normalize_advantage" else jnp.float32


def _draw(key, dim: Range | Choice, n: int):
    if isinstance(dim, Choice):
        return jnp.asarray(dim.values)[jax.random.randint(key, (n,), 0, len(dim.values))]
    if dim.log:
        return jnp.exp(jax.random.uniform(key, (n,), minval=math.log(dim.low), maxval=math.log(dim.high)))
    return jax.random.uniform(key, (n,), minval=dim.low, maxval=dim.high)


def sample_hparams(key, n: int, space=SEARCH_SPACE) -> Hyperparams:
    """n independent draws from the search space (log-uniform where the range is logarithmic)."""
    keys = jax.random.split(key, len(HYPER_FIELDS))
    return Hyperparams(**{name: _draw(k, space[name], n).astype(_dtype(name)) for name, k in zip(HYPER_FIELDS, keys)})


def initial_hparams(key, population: int, defaults: PPOConfig, space=SEARCH_SPACE) -> Hyperparams:
    """Agent 0 on the defaults, the rest drawn from the space."""
    drawn = sample_hparams(key, population, space)
    default = Hyperparams.from_config(defaults)
    return jax.tree.map(lambda d, x: x.at[0].set(jnp.asarray(d, x.dtype)), default, drawn)


# --- exploit and explore (pure, jittable) ------------------------------------------------


def select_donors(key, scores: jax.Array, num_replaced: int):
    """Truncation selection -> (source (P,) int: the agent each agent copies, itself if kept;
    replaced (P,) bool). The `num_replaced` lowest scores copy uniformly drawn agents among
    the `num_replaced` highest."""
    n = scores.shape[0]
    order = jnp.argsort(scores)  # ascending
    bottom, top = order[:num_replaced], order[n - num_replaced :]
    donors = top[jax.random.randint(key, (num_replaced,), 0, num_replaced)]
    source = jnp.arange(n).at[bottom].set(donors)
    replaced = jnp.zeros(n, bool).at[bottom].set(True)
    return source, replaced


def copy_agents(runners: ppo.Runner, hps: Hyperparams, source: jax.Array, replaced: jax.Array):
    """Every agent takes its source's parameters, optimiser state and hyperparameters; its
    envs stay its own, and a replaced agent's recent-episode buffer restarts (its next score
    must be the copied weights' own)."""
    take = lambda x: x[source]  # noqa: E731
    runners = runners.replace(
        params=jax.tree.map(take, runners.params),
        opt_state=jax.tree.map(take, runners.opt_state),
        recent_count=jnp.where(replaced, 0, runners.recent_count),
    )
    return runners, jax.tree.map(take, hps)


def perturb(key, hps: Hyperparams, mask: jax.Array, resample_p: float = 0.25, factors=(0.8, 1.25), space=SEARCH_SPACE):
    """PBT's explore on the agents in `mask`: each continuous value times a random factor,
    clipped to its range, or with probability `resample_p` redrawn; each categorical one
    redrawn with that probability. Agents outside `mask` are untouched."""
    n = mask.shape[0]
    out = {}
    for i, name in enumerate(HYPER_FIELDS):
        k_res, k_fac, k_draw = jax.random.split(jax.random.fold_in(key, i), 3)
        dim, x = space[name], getattr(hps, name)
        drawn = _draw(k_draw, dim, n).astype(x.dtype)
        redraw = jax.random.uniform(k_res, (n,)) < resample_p
        if isinstance(dim, Range):
            factor = jnp.asarray(factors, x.dtype)[jax.random.randint(k_fac, (n,), 0, len(factors))]
            moved = jnp.clip(x * factor, dim.low, dim.high)
        else:
            moved = x
        out[name] = jnp.where(mask, jnp.where(redraw, drawn, moved), x)
    return Hyperparams(**out)


def _exploit_explore(key, runners, hps, scores, num_replaced: int, resample_p: float):
    k_sel, k_exp = jax.random.split(key)
    source, replaced = select_donors(k_sel, scores, num_replaced)
    runners, hps = copy_agents(runners, hps, source, replaced)
    return runners, perturb(k_exp, hps, replaced, resample_p), source, replaced


# --- PB2's proposal (host side) -----------------------------------------------------------


def _unit(name: str, x):
    dim = SEARCH_SPACE[name]
    f = np.log if dim.log else (lambda v: v)
    return (f(np.asarray(x, np.float64)) - f(dim.low)) / (f(dim.high) - f(dim.low))


def _from_unit(name: str, u):
    dim = SEARCH_SPACE[name]
    if dim.log:
        return float(np.exp(math.log(dim.low) + u * (math.log(dim.high) - math.log(dim.low))))
    return float(dim.low + u * (dim.high - dim.low))


def pb2_propose(history: list[dict], t_now: float, count: int, rng: np.random.Generator, kappa: float = 2.0,
                candidates: int = 2000) -> list[dict]:
    """`count` settings of the continuous hyperparameters by GP-UCB (PB2).

    history: one record per agent per past interval, {"t": time (env steps) at the interval's
    end, "hp": {name: value used in it}, "gain": score at its end minus at its start}. The GP
    (scaled RBF with one length scale per input + white noise, normalised targets) is fitted
    on (t, hyperparameters in [0, 1]) -> gain; candidates are uniform in the unit cube, at t_now."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    t_scale = max(max(r["t"] for r in history), t_now, 1.0)
    x = np.array([[r["t"] / t_scale] + [_unit(n, r["hp"][n]) for n in CONTINUOUS] for r in history])
    y = np.array([r["gain"] for r in history], np.float64)
    dims = x.shape[1]
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(dims), (1e-2, 1e2)) + WhiteKernel(1e-2, (1e-6, 1.0))
    cand = np.concatenate([np.full((candidates, 1), t_now / t_scale), rng.uniform(size=(candidates, dims - 1))], axis=1)
    picks = []
    for _ in range(count):
        gp = GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=1, random_state=int(rng.integers(1 << 31)))
        with warnings.catch_warnings():  # an irrelevant input's length scale runs to its bound: expected, not a failure
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(x, y)
        mean, std = gp.predict(cand, return_std=True)
        best = int(np.argmax(mean + kappa * std))
        picks.append({n: _from_unit(n, cand[best, i + 1]) for i, n in enumerate(CONTINUOUS)})
        x, y = np.vstack([x, cand[best]]), np.append(y, mean[best])  # kriging believer
    return picks


# --- the run ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PBTConfig:
    """One population run; `ppo` is every agent's config (its total_steps is per agent)."""

    ppo: PPOConfig
    population: int = 8
    interval: int = 20  # updates between exploit/explore rounds
    replace_fraction: float = 0.25
    resample_p: float = 0.25
    proposal: str = "pbt"  # or "pb2"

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


class Population:
    """The jitted pieces of a population run for one config and mesh."""

    def __init__(self, cfg: PBTConfig, mesh: Mesh):
        self.cfg, self.mesh = cfg, mesh
        if cfg.population % mesh.devices.size:
            raise ValueError(
                f"the population ({cfg.population}) must divide over the {mesh.devices.size} devices; "
                f"choose another --population or --devices"
            )
        self.fns = fns = ppo.make_update(cfg.ppo, None)  # one agent's functions; the mesh shards agents
        self.agent_axis = NamedSharding(mesh, P("data"))

        def step(runners, hps):
            runners, metrics = jax.vmap(fns.update)(runners, hps)
            key, pool = jax.vmap(fns.refresh)(runners.key, runners.pool)
            return runners.replace(key=key, pool=pool), metrics

        sh = self.agent_axis
        self.step = jax.jit(step, donate_argnums=0, in_shardings=(sh, sh), out_shardings=(sh, sh))
        exploit_explore = functools.partial(_exploit_explore, num_replaced=cfg.num_replaced, resample_p=cfg.resample_p)
        self.exploit_explore = jax.jit(exploit_explore, in_shardings=(None, sh, sh, None), out_shardings=(sh, sh, None, None))

    def init_runners(self, key, params=None, opt_state=None, update=0) -> ppo.Runner:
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

    def abstract_state(self):
        params, opt_state = self.fns.abstract_state()
        stack = lambda s: jax.ShapeDtypeStruct((self.cfg.population,) + s.shape, s.dtype)  # noqa: E731
        return jax.tree.map(stack, params), jax.tree.map(stack, opt_state)


def _hp_rows(hps: dict, i: int) -> dict:
    return {name: (bool(hps[name][i]) if name == "normalize_advantage" else float(hps[name][i])) for name in HYPER_FIELDS}


def _scores(runners_recent) -> np.ndarray:
    ret, count = runners_recent
    n = np.maximum(count, 1)
    filled = np.arange(ret.shape[1])[None] >= ret.shape[1] - count[:, None]
    return (ret * filled).sum(1) / n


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


def train_population(
    cfg: PBTConfig,
    out: str | os.PathLike,
    resume: bool = False,
    num_devices: int | None = None,
    ckpt_minutes: float = 5.0,
    log_seconds: float = 10.0,
    time_limit_s: float | None = None,
    log=print,
) -> dict:
    """Run (or continue) a population run in `out`; returns the best agent's summary."""
    out = Path(out)
    lead = distributed.is_main()  # process 0 writes the files
    say = log if lead else (lambda *_: None)
    pop = Population(cfg, ppo.make_mesh(num_devices))
    n_agents, batch = cfg.population, cfg.ppo.batch_size
    rng = np.random.default_rng(cfg.ppo.seed)
    history: list[dict] = []  # PB2's data
    key = jax.random.key(cfg.ppo.seed)
    start_update, wall0 = 0, 0.0

    if resume:
        step_dir = ckpt.resume_step_dir(out)
        params_like, opt_like = pop.abstract_state()
        restored = ckpt.load(step_dir, params_like=params_like, opt_state_like=opt_like)
        meta = restored.meta
        start_update, wall0 = int(meta["update"]), float(meta["wall_s"])
        key = jax.random.wrap_key_data(jnp.asarray(meta["key"], jnp.uint32))
        hps = Hyperparams(**{n: jnp.asarray(meta["hparams"][n], _dtype(n)) for n in HYPER_FIELDS})
        start_scores, scores, history = np.asarray(meta["start_scores"]), np.asarray(meta["scores"]), meta["history"]
        rng = np.random.default_rng([cfg.ppo.seed, start_update])
        runners = pop.init_runners(jax.random.fold_in(key, start_update), restored.params, restored.opt_state, start_update)
        if lead:
            for name in ("curve.csv", "population.csv"):
                curves.truncate_rows(out / name, "update", start_update)
        say(f"[pbt {cfg.ppo.task}] resumed from {restored.path} at update {start_update}")
    else:
        if ckpt.latest_step_dir(out) is not None:
            raise ckpt.CheckpointError(f"{out} already holds checkpoints; pass --resume to continue it or choose another --out")
        key, k_hp, k_init = jax.random.split(key, 3)
        hps = initial_hparams(k_hp, n_agents, cfg.ppo)
        runners = pop.init_runners(k_init)
        start_scores = scores = np.zeros(n_agents)
        if lead:
            out.mkdir(parents=True, exist_ok=True)
            for name in ("curve.csv", "population.csv"):
                (out / name).unlink(missing_ok=True)
    hps = distributed.put(hps, pop.agent_axis)
    if lead:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(dict(pbt=cfg.to_dict(), devices=pop.mesh.devices.size,
                                                         processes=jax.process_count()), indent=2))
    curve_fields = ["update", "agent_env_steps", "total_env_steps", "wall_s", "steps_per_s"] + [f"return_{a}" for a in range(n_agents)]
    files = {}
    if lead:
        for name, fields in (("curve.csv", curve_fields), ("population.csv", POP_FIELDS)):
            new = not (out / name).exists()
            f = open(out / name, "a", newline="")
            files[name] = (f, csv.DictWriter(f, fields))
            if new:
                files[name][1].writeheader()

    def write_population(interval, update, scores, donors, hp_host):
        if not lead:
            return
        f, w = files["population.csv"]
        for a in range(n_agents):
            w.writerow(dict(interval=interval, update=update, agent_env_steps=update * batch, agent=a, score=float(scores[a]),
                            start_score=float(start_scores[a]), donor=int(donors[a]), **_hp_rows(hp_host, a)))
        f.flush()

    def save(update, wall):
        hp_host = distributed.fetch(hps.to_dict())
        meta = dict(update=update, wall_s=wall, key=np.asarray(jax.random.key_data(key)).tolist(),
                    hparams={n: v.tolist() for n, v in hp_host.items()}, start_scores=start_scores.tolist(),
                    scores=scores.tolist(), history=history)
        config = dict(network=cfg.ppo.network.to_dict(), ppo=cfg.ppo.to_dict(), pbt=cfg.to_dict())
        ckpt.save(out / ckpt.CKPT_DIR, update * batch * n_agents, runners.params, config, meta, opt_state=runners.opt_state)

    if start_update == 0:
        write_population(0, 0, np.zeros(n_agents), np.full(n_agents, -1), distributed.fetch(hps.to_dict()))
    num_updates = cfg.ppo.num_updates
    say(f"[pbt {cfg.ppo.task}] {n_agents} agents x {num_updates} updates x {batch:,} samples, exploit every {cfg.interval} "
        f"updates ({cfg.proposal}), {pop.mesh.devices.size} device(s) in {jax.process_count()} process(es), out {out}")
    t_start = time.perf_counter()
    last_log = last_ckpt = t_start
    timed_steps, timed_s, update = 0, 0.0, start_update
    try:
        while update < num_updates:
            if time_limit_s is not None and time.perf_counter() - t_start >= time_limit_s:
                say(f"[pbt {cfg.ppo.task}] time limit reached")
                break
            t0 = time.perf_counter()
            runners, metrics = pop.step(runners, hps)
            *recent, loss = distributed.fetch((runners.recent_return, runners.recent_count, metrics["total_loss"]))
            dt = time.perf_counter() - t0
            if update > start_update:  # the first call compiles
                timed_steps, timed_s = timed_steps + batch * n_agents, timed_s + dt
            update += 1
            # a score needs RECENT episodes since the agent's last copy: the first few to finish are the short,
            # successful ones (a copied agent looked near-perfect for a few updates); until then it keeps its donor's
            scores = np.where(recent[1] >= ppo.RECENT, _scores(recent), start_scores)
            if not np.all(np.isfinite(loss)):
                bad = np.flatnonzero(~np.isfinite(loss)).tolist()
                raise ppo.TrainingDiverged(f"non-finite loss in update {update} for agents {bad}; stopped, the last checkpoint is kept")
            now = time.perf_counter()
            sps = timed_steps / timed_s if timed_s else batch * n_agents / dt
            if lead:
                f, w = files["curve.csv"]
                w.writerow(dict(update=update, agent_env_steps=update * batch, total_env_steps=update * batch * n_agents,
                                wall_s=round(wall0 + now - t_start, 2), steps_per_s=round(sps),
                                **{f"return_{a}": float(scores[a]) for a in range(n_agents)}))
                f.flush()
            # no round in the last interval: the hyperparameters reported for the best agent are the ones it trained with
            if update % cfg.interval == 0 and update + cfg.interval <= num_updates:
                hp_before = distributed.fetch(hps.to_dict())
                history.extend(dict(t=update * batch, hp=_hp_rows(hp_before, a), gain=float(scores[a] - start_scores[a]))
                               for a in range(n_agents))
                key, k_round = jax.random.split(key)
                runners, hps, source, replaced = pop.exploit_explore(k_round, runners, hps, jnp.asarray(scores, jnp.float32))
                source, replaced = distributed.fetch((source, replaced))
                if cfg.proposal == "pb2" and update // cfg.interval >= 2:
                    hp_host = {n: v.copy() for n, v in distributed.fetch(hps.to_dict()).items()}
                    for a, pick in zip(np.flatnonzero(replaced), pb2_propose(history, update * batch, int(replaced.sum()), rng)):
                        for n, v in pick.items():
                            hp_host[n][a] = v
                    hps = distributed.put(Hyperparams(**{n: jnp.asarray(hp_host[n], _dtype(n)) for n in HYPER_FIELDS}), pop.agent_axis)
                start_scores = np.where(replaced, scores[source], scores)
                write_population(update // cfg.interval, update, scores, np.where(replaced, source, -1), distributed.fetch(hps.to_dict()))
                say(f"[pbt {cfg.ppo.task}] exploit at update {update}: agents {np.flatnonzero(replaced).tolist()} "
                    f"copy {source[replaced].tolist()}")
            if now - last_log >= log_seconds or update == num_updates:
                best = int(np.argmax(scores))
                say(f"[pbt {cfg.ppo.task}] update {update}/{num_updates} env steps {update * batch * n_agents:,} "
                    f"{sps:,.0f} steps/s | return100 best {scores[best]:.3f} (agent {best}) mean {scores.mean():.3f}")
                last_log = now
            if now - last_ckpt >= 60 * ckpt_minutes and update < num_updates:
                save(update, wall0 + now - t_start)
                if lead:
                    plot_population(out, n_agents)
                last_ckpt = time.perf_counter()
    finally:
        for f, _ in files.values():
            f.close()
    wall = wall0 + time.perf_counter() - t_start
    if update > start_update:
        save(update, wall)
    hp_host = distributed.fetch(hps.to_dict())
    best = int(np.argmax(scores))
    best_hp = _hp_rows(hp_host, best)
    best_params = jax.tree.map(lambda x: x[best], distributed.fetch(runners.params))
    best_cfg = cfg.ppo.replace(**best_hp)
    best_dir = out / "best"
    if lead:
        plot_population(out, n_agents)
        (out / "best_hparams.json").write_text(json.dumps(best_hp, indent=2))
        if ckpt.latest_step_dir(best_dir) is not None:
            shutil.rmtree(best_dir)
    # every process takes part in the save (orbax); the parameters are host copies, identical everywhere
    ckpt.save(best_dir / ckpt.CKPT_DIR, update * batch, best_params,
              dict(network=cfg.ppo.network.to_dict(), ppo=best_cfg.to_dict()),
              dict(update=update, wall_s=wall, pbt_agent=best, pbt_run=str(out), total_env_steps=update * batch * n_agents),
              max_to_keep=1)  # fmt: skip
    status = "done" if update >= num_updates else "stopped (--resume continues)"
    say(f"[pbt {cfg.ppo.task}] {status} at update {update}: {update * batch * n_agents:,} env steps in {wall:.0f} s; "
        f"best agent {best} return100 {scores[best]:.3f}; {best_dir}, {out / 'best_hparams.json'}")
    return dict(best_agent=best, best_score=float(scores[best]), hparams=best_hp, update=update, wall_s=wall,
                steps_per_s=timed_steps / timed_s if timed_s else float("nan"))


# --- CLI ----------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    d, dp = PPOConfig(), PBTConfig(PPOConfig())
    p = argparse.ArgumentParser(prog="train/pbt.py", description="Population-based training of jaxgrid PPO agents.")
    p.add_argument("--task", required=True, choices=jaxgrid.TASKS)
    p.add_argument("--population", type=int, default=dp.population)
    p.add_argument("--steps", type=int, default=None, help="env steps summed over the population (default population x 2M)")
    p.add_argument("--interval", type=int, default=dp.interval, help="updates between exploit/explore rounds")
    p.add_argument("--proposal", choices=("pbt", "pb2"), default=dp.proposal)
    p.add_argument("--replace-fraction", type=float, default=dp.replace_fraction)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--out", default=None, help="run directory (default runs/pbt-<task>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--num-envs", type=int, default=256, help="envs per agent")
    p.add_argument("--num-steps", type=int, default=d.num_steps, help="rollout length (the same for every agent)")
    p.add_argument("--epochs", type=int, default=d.num_epochs, help="epochs (the same for every agent)")
    p.add_argument("--minibatches", type=int, default=4, help="minibatches per epoch (the same for every agent)")
    p.add_argument("--pool-size", type=int, default=1024, help="layouts per agent")
    p.add_argument("--rooms", default=None, help="room counts to draw from, e.g. 1 or 2,3,4 (default: the task's)")
    p.add_argument("--devices", type=int, default=None, help="shard the agents over the first N devices (default all)")
    p.add_argument("--ckpt-minutes", type=float, default=5.0)
    p.add_argument("--log-seconds", type=float, default=10.0)
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES")
    distributed.add_cli_args(p)
    return p.parse_args(argv)


def config_from_args(args) -> PBTConfig:
    if args.population < 2:  # one agent is a plain run (the throughput benchmark times it as a baseline)
        raise ValueError(f"--population: PBT needs at least 2 agents, got {args.population}")
    rooms = None if args.rooms is None else tuple(int(r) for r in args.rooms.split(","))
    total = args.steps or args.population * 2_000_000
    agent = PPOConfig(
        task=args.task, total_steps=max(1, total // args.population), num_envs=args.num_envs, num_steps=args.num_steps,
        num_epochs=args.epochs, num_minibatches=args.minibatches, seed=args.seed, room_counts=rooms,
        pool_size=args.pool_size, pool_refresh=min(PPOConfig.pool_refresh, args.pool_size),
    )  # fmt: skip
    return PBTConfig(agent, population=args.population, interval=args.interval, replace_fraction=args.replace_fraction,
                     proposal=args.proposal)


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out or f"runs/pbt-{args.task}-s{args.seed}")
    try:
        distributed.initialize_from_args(args)
        if args.resume:
            step_dir = ckpt.resume_step_dir(out)
            saved = ckpt.load(step_dir).config["pbt"]
            cfg = PBTConfig(**dict(saved, ppo=PPOConfig.from_dict(saved["ppo"])))
            if cfg.ppo.task != args.task:
                raise ValueError(f"--resume: {out} is a {cfg.ppo.task!r} run, not {args.task!r}")
        else:
            cfg = config_from_args(args)
        train_population(cfg, out, resume=args.resume, num_devices=args.devices, ckpt_minutes=args.ckpt_minutes,
                         log_seconds=args.log_seconds, time_limit_s=None if args.time_limit is None else 60 * args.time_limit)
    except (ckpt.CheckpointError, ppo.TrainingDiverged, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1 if isinstance(e, ppo.TrainingDiverged) else 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
