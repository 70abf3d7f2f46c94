"""Several processes (hosts) as one JAX program: `jax.distributed` set-up and host-side reads.

    # two processes (on one machine or two), each with its own devices:
    python train/pbt.py --task goto_goal --population 4 --coordinator HOST0:1234 --num-processes 2 --process-id 0
    python train/pbt.py --task goto_goal --population 4 --coordinator HOST0:1234 --num-processes 2 --process-id 1

After `initialize`, `jax.devices()` lists every process's devices, so the 1-D meshes that
train/ppo.py and train/pbt.py build span all hosts and the same jitted programs run
unchanged (on CPUs the cross-process collectives go over gloo). Every process runs the
same host loop on the same seeds; arrays that span other hosts' devices cannot be read
directly, hence `fetch`, and only process 0 writes logs, CSVs and plots (`is_main`), while
every process takes part in an orbax checkpoint save, as orbax requires.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np
from jax.experimental import multihost_utils


def add_cli_args(parser: argparse.ArgumentParser):
    g = parser.add_argument_group("multi-host (jax.distributed; omit for one process)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address, the same for every process")
    g.add_argument("--num-processes", type=int, default=None)
    g.add_argument("--process-id", type=int, default=None)


def initialize_from_args(args: argparse.Namespace):
    """`jax.distributed.initialize` when --coordinator is given (before any other JAX call)."""
    if args.coordinator is None:
        if args.num_processes not in (None, 1) or args.process_id not in (None, 0):
            raise ValueError("--num-processes / --process-id need --coordinator HOST:PORT")
        return
    if args.num_processes is None or args.process_id is None:
        raise ValueError("--coordinator needs --num-processes and --process-id")
    if not 0 <= args.process_id < args.num_processes:
        raise ValueError(f"--process-id must be in 0..{args.num_processes - 1}, got {args.process_id}")
    jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)


def is_main() -> bool:
    return jax.process_index() == 0


def put(tree, shardings):
    """`jax.device_put` that also works when the shardings span several processes: there
    JAX only accepts host data (each process passes the same values), so device arrays go
    through NumPy first, and PRNG keys through their raw key data; arrays already placed with
    that sharding (a restored run state) and tracers are passed to `jax.device_put` as they are."""
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def leaf(x, sharding):
        if isinstance(x, jax.core.Tracer) or (isinstance(x, jax.Array) and x.sharding == sharding):
            return jax.device_put(x, sharding)  # traced (e.g. eval_shape), or already in place (restored sharded)
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = jax.device_put(np.asarray(jax.random.key_data(x)), sharding)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        return jax.device_put(np.asarray(x), sharding)

    if isinstance(shardings, jax.sharding.Sharding):
        return jax.tree.map(lambda x: leaf(x, shardings), tree)
    return jax.tree.map(leaf, tree, shardings)


def fetch(tree):
    """Host NumPy copies of a tree of arrays, also of arrays sharded over other processes' devices."""

    def leaf(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(leaf, tree)
