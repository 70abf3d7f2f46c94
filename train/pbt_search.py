"""PBT's search: the hyperparameter space (paper Table A1), drawing from it, exploit (truncation
selection, copying agents) and explore (PBT's perturbation, pure and jittable; PB2's GP-UCB
proposal on the host). train/pbt.py runs the population; docs/DESIGN.md, "Population-based
training", says why each rule is as it is.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from train.ppo_config import HYPER_FIELDS, Hyperparams, PPOConfig
from train.ppo_update import RECENT, Runner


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


def copy_agents(runners: Runner, hps: Hyperparams, source: jax.Array, replaced: jax.Array):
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


def gated_scores(recent_return: np.ndarray, recent_count: np.ndarray, start_scores: np.ndarray) -> np.ndarray:
    """Each agent's score (P,): the mean of its last RECENT episodes (recent_return (P, RECENT),
    recent_count (P,)) once it has finished RECENT since its last copy; until then the score it
    started the interval with (a copied agent: its donor's), because the first episodes to end
    after a copy are the short, successful ones."""
    filled = np.arange(recent_return.shape[1])[None] >= recent_return.shape[1] - recent_count[:, None]
    mean = (recent_return * filled).sum(1) / np.maximum(recent_count, 1)
    return np.where(recent_count >= RECENT, mean, start_scores)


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
