"""Executors: a checkpoint or a name turned into the batched policy the eval and plan loops run.

A policy is a hashable function (policy_params, env states (E,), stacked obs (E,), key) ->
actions (E,) int32 (train/evaluate.py's loop also takes a stateful pair, as the explorer's);
an `Executor` pairs one with its parameters.
train/evaluate.py plays them on fixed eval episodes, train/hierarchy.py under a planner,
and benchmarks/ build theirs here (`make_executor`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

import jaxgrid
from jaxgrid.wrappers import N_FRAMES
from train import checkpoint as ckpt
from train.explorer import FRAME_STACK_WINDOW, explorer_policy
from train.network import ActorCritic, NetworkConfig, init_params
from train.oracle import oracle_action

EXPLORERS = ("explorer", "explorer-all")  # train/explorer.py on the frame stack's views / on every view
EXPERTS = ("oracle", *EXPLORERS)  # executors that need no checkpoint
POLICIES = ("model", *EXPERTS, "random")


@dataclass(frozen=True)
class Executor:
    """A batched policy (policy_params, env states (E,), stacked obs (E,), key) -> actions (E,) int32,
    as below; `policy` must be hashable (it keys the compiled loop)."""

    name: str
    policy: Callable
    params: object = None
    frames: int = N_FRAMES  # the frame stack the policy reads (a network's `NetworkConfig.frames`)


# --- policies: (policy_params, env states (E,), stacked obs (E,), key) -> actions (E,) ----


@functools.lru_cache(maxsize=None)
def model_policy(config: NetworkConfig):
    """Greedy (argmax) actions of the network; policy_params = (params, mission table). A network with a
    recurrent core gives the stateful pair (`stateful`), its memory zero at the first step and carried after."""
    model = ActorCritic(config)
    if config.core:

        def init(states):
            return jnp.zeros(states.step_count.shape + (config.core,), jnp.float32)

        def act_recurrent(policy_params, state, obs, key, memory):
            params, table = policy_params
            pi, _, memory_out = model.apply({"params": params}, obs, memory, table, method=ActorCritic.recurrent)
            return jnp.argmax(pi.logits, axis=-1).astype(jnp.int32), memory_out

        return init, act_recurrent

    def act(policy_params, state, obs, key):
        params, table = policy_params
        pi, _ = model.apply({"params": params}, obs, table)
        return jnp.argmax(pi.logits, axis=-1).astype(jnp.int32)

    return act


def oracle_policy(policy_params, state, obs, key):
    """The breadth-first-search expert of train/oracle.py on the true state: a perfect executor."""
    return jax.vmap(oracle_action)(state)


def random_policy(policy_params, state, obs, key):
    return jax.random.randint(key, state.step_count.shape, 0, jaxgrid.NUM_ACTIONS)


@functools.lru_cache(maxsize=None)
def stateful(policy):
    """Any policy as the stateful pair (init(states) -> carry, act(params, states, stacked, key, carry) ->
    (actions, carry)) the episode loops run; a plain policy gets an empty carry. Cached: the pair keys compiles."""
    if isinstance(policy, tuple):
        return policy
    return (lambda states: ()), (lambda p, s, o, k, c: (policy(p, s, o, k), c))


def builtin_policy(name: str, env_params: jaxgrid.EnvParams):
    """The policy of a POLICIES name other than "model": the oracle, the expert on the frame stack's views
    (`explorer`) or on every view since the start (`explorer-all`, train/explorer.py), or random."""
    if name in EXPLORERS:
        return explorer_policy(FRAME_STACK_WINDOW if name == "explorer" else 0, env_params.see_through_walls)
    return {"oracle": oracle_policy, "random": random_policy}[name]


# --- checkpoints -------------------------------------------------------------------------


def load_model(path) -> tuple[ActorCritic, dict, ckpt.Checkpoint]:
    """The network and parameters of a checkpoint (built from the config stored with it)."""
    peek = ckpt.load(path)
    if "moe" in peek.config:
        raise ckpt.CheckpointError(f"{peek.path} is a mixture-of-experts checkpoint (train/moe.py): a gate over "
                                   "four experts, not one network; load it as an executor (load_executor)")
    try:
        config = NetworkConfig.from_dict(peek.config["network"])
    except (TypeError, ValueError) as e:
        raise ckpt.CheckpointError(f"checkpoint at {peek.path} has an unreadable network config: {e}") from None
    model, like = init_params(jax.random.key(0), config)
    restored = ckpt.load(peek.path, params_like=like)
    return model, restored.params, restored


def load_executor(name: str, path) -> tuple[Executor, dict]:
    """The greedy executor of a checkpoint and its metadata (checkpoint path, trained env steps
    and task); a mixture-of-experts checkpoint (train/moe.py) gives its routed executor. Raises
    `train.checkpoint.CheckpointError` when the checkpoint cannot be read."""
    peek = ckpt.load(path)
    if "moe" in peek.config:
        from train.moe import load_moe_executor  # lazy: train/moe.py imports this module

        return load_moe_executor(name, peek)
    model, params, restored = load_model(peek.path)
    table = jax.jit(lambda p: model.apply({"params": p}, method=ActorCritic.mission_table))(params)
    meta = dict(checkpoint=str(restored.path), trained_env_steps=restored.meta.get("env_steps"),
                trained_task=restored.config.get("ppo", {}).get("task"))  # fmt: skip
    return Executor(name, model_policy(model.config), (params, table), model.config.frames), meta


def make_executor(name: str, path: str | None) -> tuple[Executor | None, dict | str]:
    """One of EXPERTS (no checkpoint) or a checkpoint's executor -> (Executor, metadata), or
    (None, "skipped: <reason>") when the checkpoint cannot be loaded."""
    if name in EXPERTS:
        return Executor(name, builtin_policy(name, jaxgrid.EnvParams())), dict(checkpoint=None)
    try:
        return load_executor(name, path)
    except ckpt.CheckpointError as err:
        return None, f"skipped: {err}"
