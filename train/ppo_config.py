"""PPO's configuration: `PPOConfig` (one run, static: it fixes the program's shapes) and
`Hyperparams` (the values that leave the shapes alone, so train/pbt.py can vmap one update
over agents with different values).

Defaults are SPEC Part B 4, except the env count, rollout length and minibatch count
(ours, for speed: docs/DESIGN.md, "PPO's batch shape"). Each field's `help` metadata is its
command-line help (train/cli.py generates the flags from these dataclasses).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from flax import struct

import jaxgrid
from jaxgrid.missions import KIND_NAMES, MISSION_KIND
from train.cli import config_field
from train.network import NetworkConfig


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """One training run."""

    task: str = config_field("goto_goal", "the world to train in", choices=jaxgrid.TASKS)
    total_steps: int = config_field(20_000_000, "total env steps", aliases=("--steps",))
    num_envs: int = config_field(1024, "envs stepped side by side")
    num_steps: int = config_field(16, "rollout length per env and update")
    num_epochs: int = config_field(4, "epochs over each rollout", aliases=("--epochs",))
    num_minibatches: int = config_field(4, "minibatches per epoch", aliases=("--minibatches",))
    gamma: float = config_field(0.8108071290665859, "discount")
    gae_lambda: float = config_field(0.9452281119742252, "GAE lambda")
    clip_eps: float = config_field(0.1, "policy ratio clip range")
    clip_vf: float = config_field(0.08341734780140342, "value clip range around the old value")
    ent_coef: float = config_field(0.045732238989694494, "entropy bonus weight")
    vf_coef: float = config_field(0.8177283657817492, "value loss weight")
    max_grad_norm: float = config_field(0.5215982006116593, "global gradient-norm clip")
    lr_init: float = config_field(3e-4, "Adam learning rate at the first update (linear decay)")
    lr_final: float = config_field(3e-6, "learning rate at the last update")
    adam_eps: float = config_field(1e-8, "Adam epsilon")
    normalize_advantage: bool = config_field(True, "normalise advantages per minibatch")
    pool_size: int = config_field(4096, "pre-generated layouts episodes reset from")
    pool_refresh: int = config_field(256, "fresh layouts written into the pool after every update")
    seed: int = config_field(42, "PRNG seed")
    room_counts: tuple[int, ...] | None = config_field(
        None, "room counts to draw from, e.g. 1 or 2,3,4 (none: the task's)", aliases=("--rooms",)
    )
    subtasks: tuple[str, ...] | None = config_field(
        None, "task all only: the subtask kinds drawn uniformly per episode, a kind repeated to weight it, e.g. "
        "goto_object,toggle,pickup,pickup,goto_goal (none: the four once each)", metavar="KIND[,KIND...]",
    )  # fmt: skip
    start_states: str | None = config_field(
        None, "also start episodes from the fixed states in this file (train/start_states.py)", metavar="FILE"
    )
    start_fraction: float = config_field(0.5, "share of the episodes that start from --start-states")
    start_history: bool = config_field(False, "episodes from --start-states begin with the frames seen before them "
                                       "(the file's history: the plan loop carries the executor's frame stack over a "
                                       "hand-over); otherwise with an empty stack")
    network: NetworkConfig = config_field(NetworkConfig(), "the executor's layer sizes")

    def __post_init__(self):
        if self.task not in jaxgrid.TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose one of {', '.join(jaxgrid.TASKS)}")
        for name in ("total_steps", "num_envs", "num_steps", "num_epochs", "num_minibatches", "pool_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"num_envs x num_steps = {self.batch_size} is not divisible by {self.num_minibatches} minibatches"
            )
        if self.network.core and self.num_envs % self.num_minibatches:
            # with a recurrent core a minibatch is whole rollouts of num_envs / num_minibatches envs
            raise ValueError(f"a recurrent core's minibatches are envs: num_envs = {self.num_envs} is not divisible "
                             f"by {self.num_minibatches} minibatches")  # fmt: skip
        if self.num_steps > self.env_params().max_steps:
            # GAE's truncation bootstrap keeps one final obs per env per rollout
            raise ValueError(f"num_steps must be <= max_steps ({self.env_params().max_steps}), got {self.num_steps}")
        if not 0 < self.pool_refresh <= self.pool_size:
            raise ValueError(f"pool_refresh must be in 1..pool_size ({self.pool_size}), got {self.pool_refresh}")
        if self.subtasks is not None and self.task != "all":
            raise ValueError(f"subtasks reweights task all's mix; task {self.task} has its own, got {self.subtasks!r}")
        if not 0.0 < self.start_fraction <= 1.0:
            raise ValueError(f"start_fraction must be in (0, 1], got {self.start_fraction}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        return max(1, math.ceil(self.total_steps / self.batch_size))

    def env_params(self) -> jaxgrid.EnvParams:
        overrides = {} if self.room_counts is None else {"room_counts": tuple(self.room_counts)}
        if self.subtasks is not None:
            overrides["subtasks"] = tuple(self.subtasks)
        return jaxgrid.params_for_task(self.task, **overrides)

    def replace(self, **changes) -> PPOConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["network"] = self.network.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PPOConfig:
        d = dict(d)
        d["network"] = NetworkConfig.from_dict(d["network"]) if "network" in d else NetworkConfig()
        for name in ("room_counts", "subtasks"):  # JSON lists back to tuples
            if d.get(name) is not None:
                d[name] = tuple(d[name])
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in fields})


def task_mission_ids(params: jaxgrid.EnvParams) -> np.ndarray:
    """The mission ids a world can produce: the rows of the mission table a gradient step needs."""
    kinds = [KIND_NAMES.index(s) for s in params.subtasks]
    return np.flatnonzero(np.isin(MISSION_KIND, kinds)).astype(np.int32)


@struct.dataclass
class Hyperparams:
    """The PPO hyperparameters that leave the program's shapes alone, so they can differ per
    agent of a vmapped population and change during a run (train/pbt.py). A plain run holds
    Python floats (constants in the compiled update, as if read from the config); a
    population holds one array per field with a leading agent axis."""

    lr_init: Any
    lr_final: Any
    gamma: Any
    gae_lambda: Any
    clip_eps: Any
    clip_vf: Any
    ent_coef: Any
    vf_coef: Any
    max_grad_norm: Any
    normalize_advantage: Any  # bool

    @classmethod
    def from_config(cls, cfg: PPOConfig) -> Hyperparams:
        return cls(**{name: getattr(cfg, name) for name in HYPER_FIELDS})

    def to_dict(self) -> dict:
        return {name: getattr(self, name) for name in HYPER_FIELDS}


HYPER_FIELDS = tuple(f.name for f in dataclasses.fields(Hyperparams))


def read_hparams(path) -> dict:
    """Hyperparams fields from a JSON file (e.g. train/pbt.py's best_hparams.json), with a clear
    error for a bad file or an unknown key."""
    try:
        values = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--hparams {path}: cannot read a JSON object ({e})") from None
    if not isinstance(values, dict):
        raise ValueError(f"--hparams {path}: expected a JSON object of hyperparameters")
    unknown = sorted(set(values) - set(HYPER_FIELDS))
    if unknown:
        raise ValueError(f"--hparams {path}: unknown hyperparameters {unknown}; known: {', '.join(HYPER_FIELDS)}")
    bad = sorted(k for k, v in values.items() if not isinstance(v, (int, float, bool)))
    if bad:
        raise ValueError(f"--hparams {path}: {', '.join(bad)} must be numbers")
    return {k: bool(v) if k == "normalize_advantage" else float(v) for k, v in values.items()}
