"""Checkpoints with orbax: parameters, optimiser state, the run's configuration and counters.

Layout (one orbax step directory per save, inside a run's `ckpt/` folder):

    RUN/ckpt/<env_step>/params      the network parameters (StandardSave)
                       /opt_state   the optimiser state, for `--resume` (optional)
                       /run_state   the rest a trainer carries between updates (envs, layout pool, PRNG key,
                                    episode statistics), for an exact `--resume` (optional; only resume reads it)
                       /config      JSON: {"format", "network": NetworkConfig, "task", and the trainer's
                                    own config: "ppo" (PPOConfig fields), "pbt" or "distill"}
                       /meta        JSON: {"env_steps", "update", "key", "wall_s", ...}
                       /sha256.json the SHA-256 of every file above, written after orbax finishes

`load(path)` verifies the checksums of the items it reads (a step saved before checksums existed,
like the older committed models, has no sha256.json and loads unverified; its parameters are
still checked finite). `--resume` takes the newest step whose checksums hold (`newest_valid_step`).

`load(path)` also accepts a run directory, its `ckpt/` folder (the latest step is used) or one
step directory, so a committed model can be a copied step directory of any name. Every
failure (missing path, not a checkpoint, unreadable or corrupt files) is a
`CheckpointError` whose message names the path; the CLIs print it as one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

FORMAT = 1
CKPT_DIR = "ckpt"
REQUIRED_ITEMS = ("params", "config", "meta")
CHECKSUMS = "sha256.json"  # {"files": {path relative to the step directory: hex SHA-256}}


class CheckpointError(Exception):
    """A checkpoint is missing, incomplete or unreadable; the message names the path."""


@dataclasses.dataclass
class Checkpoint:
    path: Path  # the step directory that was read
    params: Any
    config: dict  # {"format", "network", "ppo"}
    meta: dict  # {"env_steps", "update", "key", ...}
    opt_state: Any = None  # only when asked for (`opt_state_like`)
    run_state: Any = None  # only when asked for (`run_state_like`) and saved


def trained_task(config: dict) -> str | None:
    """The task a checkpoint's executor was trained on: the config's "task" (older PPO checkpoints:
    their "ppo" config's), or None when it names none."""
    return config.get("task") or config.get("ppo", {}).get("task")


def _quiet_orbax():
    # orbax logs every save/restore at INFO and warns (through absl) that a sub-item has no
    # step-level metadata file when `load` reads the params' metadata: noise in a training log
    logging.getLogger("absl").setLevel(logging.ERROR)


def save(
    run_ckpt_dir: str | os.PathLike,
    env_steps: int,
    params,
    config: dict,
    meta: dict,
    opt_state=None,
    max_to_keep: int = 3,
    run_state=None,
) -> Path:
    """Write step `env_steps` under `run_ckpt_dir` (created if needed), keeping the newest `max_to_keep`.
    `run_state` (a tree of arrays, sharded or not) is what `--resume` needs beyond the parameters and
    optimiser state to continue bit for bit; it gets its own item, so loading a model never reads it."""
    _quiet_orbax()
    directory = Path(run_ckpt_dir).absolute()
    items = dict(
        params=ocp.args.StandardSave(params),
        config=ocp.args.JsonSave(dict(config, format=FORMAT)),
        meta=ocp.args.JsonSave(dict(meta, env_steps=int(env_steps))),
    )
    if opt_state is not None:
        items["opt_state"] = ocp.args.StandardSave(opt_state)
    if run_state is not None:
        items["run_state"] = ocp.args.StandardSave(run_state)
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, enable_async_checkpointing=False, create=True)
    with ocp.CheckpointManager(directory, options=options) as manager:
        manager.save(int(env_steps), args=ocp.args.Composite(**items), force=True)
        manager.wait_until_finished()
    step_dir = directory / str(int(env_steps))
    if jax.process_index() == 0:
        write_checksums(step_dir)
    return step_dir


# --- integrity ---------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_checksums(step_dir: Path):
    """sha256.json for every file of a finished step directory (written to a temporary name,
    fsynced, then renamed: a reader sees the whole file or none)."""
    files = {p.relative_to(step_dir).as_posix(): _sha256(p)
             for p in sorted(step_dir.rglob("*")) if p.is_file() and p.name != CHECKSUMS}  # fmt: skip
    tmp = step_dir / (CHECKSUMS + ".tmp")
    with open(tmp, "w") as f:
        json.dump({"files": files}, f, indent=0)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, step_dir / CHECKSUMS)


def verify(step_dir: Path, items=None) -> bool:
    """Check the step's files against its sha256.json: those of `items` (default: all) and the
    step's own top-level files. True when verified, False when the step has no checksums (saved
    before they existed); a CheckpointError naming the step and the first bad file otherwise."""
    listing = step_dir / CHECKSUMS
    if not listing.exists():
        return False
    where = f"corrupt or unreadable checkpoint at {step_dir}" + (f" (step {step_dir.name})" if step_dir.name.isdigit() else "")
    try:
        files = json.loads(listing.read_text()).get("files")
    except (OSError, ValueError, AttributeError):
        files = None
    if not isinstance(files, dict):
        raise CheckpointError(f"{where}: its {CHECKSUMS} is unreadable")
    for name, digest in files.items():
        top = name.split("/", 1)[0]
        if items is not None and "/" in name and top not in items:
            continue
        path = step_dir / name
        if not path.is_file():
            raise CheckpointError(f"{where}: {name} is missing")
        if _sha256(path) != digest:
            raise CheckpointError(f"{where}: {name} fails its SHA-256 checksum")
    return True


def step_dirs(directory: Path) -> list[Path]:
    """The step directories of a checkpoint folder, oldest first ([] when it does not exist)."""
    if not directory.is_dir():
        return []
    return sorted((p for p in directory.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))


def resolve(path: str | os.PathLike) -> Path:
    """The step directory `path` names: itself, or the latest step of a run or `ckpt/` folder."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"no checkpoint at {p}: the path does not exist")
    if not p.is_dir():
        raise CheckpointError(f"not a checkpoint: {p} is a file, expected a checkpoint directory")
    if (p / CKPT_DIR).is_dir():
        p = p / CKPT_DIR
    if not (p / "params").exists():
        steps = step_dirs(p)
        if not steps:
            raise CheckpointError(f"no checkpoint at {p}: no step directories and no params/ inside")
        p = steps[-1]
    missing = [item for item in REQUIRED_ITEMS if not (p / item).exists()]
    if missing:
        raise CheckpointError(f"incomplete checkpoint at {p}: missing {', '.join(missing)}")
    return p


def latest_step_dir(run_dir: str | os.PathLike) -> Path | None:
    """The newest step directory of a run, or None if it has none (for `--resume`)."""
    steps = step_dirs(Path(run_dir) / CKPT_DIR)
    return steps[-1] if steps else None


def newest_valid_step(run_dir: str | os.PathLike) -> tuple[Path | None, list[tuple[Path, str]]]:
    """(the newest step directory of a run whose checksums hold, or None; the newer steps
    skipped as corrupt, newest first, each with the reason)."""
    directory = Path(run_dir) / CKPT_DIR
    skipped = []
    for step_dir in reversed(step_dirs(directory)):
        try:
            verify(step_dir)
            return step_dir, skipped
        except CheckpointError as e:
            skipped.append((step_dir, str(e)))
    return None, skipped


def resume_step_dir(run_dir: str | os.PathLike) -> Path:
    """The newest valid step directory of a run for `--resume`, or a CheckpointError naming the folder."""
    step_dir, skipped = newest_valid_step(run_dir)
    if step_dir is None:
        why = f": every step is corrupt ({skipped[0][1]})" if skipped else ""
        raise CheckpointError(f"--resume: no {'valid ' if skipped else ''}checkpoint under {Path(run_dir) / CKPT_DIR}{why}")
    return step_dir


def set_aside(step_dir: Path) -> Path:
    """Rename a corrupt step directory to `corrupt-<step>` (kept for inspection, no longer a step:
    a resumed run may save that step again)."""
    target = step_dir.with_name(f"corrupt-{step_dir.name}")
    n = 1
    while target.exists():
        target, n = step_dir.with_name(f"corrupt-{step_dir.name}.{n}"), n + 1
    step_dir.rename(target)
    return target


def _restore_target(tree):
    """ShapeDtypeStructs to restore into. A leaf without a `jax.sharding.Sharding` goes to this
    process's first device, so loading never depends on the device topology the checkpoint
    was saved with (a model trained on 2 devices loads on 1, and the other way round)."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def leaf(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding if isinstance(sharding, jax.sharding.Sharding) else device)

    return jax.tree.map(leaf, tree)


def load(path: str | os.PathLike, params_like=None, opt_state_like=None, run_state_like=None) -> Checkpoint:
    """Read a checkpoint. `params_like` / `opt_state_like` / `run_state_like` are trees of arrays or
    `jax.ShapeDtypeStruct`s giving the structure (and sharding) to restore into; without
    `params_like` the parameters come back as nested dicts of arrays, and the optimiser
    state is only read when `opt_state_like` is given. The run state is read when
    `run_state_like` is given and the step has one (steps saved before it existed: None)."""
    _quiet_orbax()
    step_dir = resolve(path)
    if opt_state_like is not None and not (step_dir / "opt_state").exists():
        raise CheckpointError(f"checkpoint at {step_dir} has no optimiser state (saved params-only), cannot resume")
    if not (step_dir / "run_state").exists():
        run_state_like = None
    asked = tuple(name for name, like in (("opt_state", opt_state_like), ("run_state", run_state_like)) if like is not None)
    verify(step_dir, REQUIRED_ITEMS + asked)
    if params_like is None:  # the saved structure, read from the checkpoint's own metadata
        try:
            params_like = ocp.StandardCheckpointer().metadata(step_dir.absolute() / "params").item_metadata.tree
        except Exception as e:
            raise CheckpointError(f"corrupt or unreadable checkpoint at {step_dir}: no readable params metadata ({type(e).__name__})") from None
    items = dict(
        params=ocp.args.StandardRestore(_restore_target(params_like)),
        config=ocp.args.JsonRestore(),
        meta=ocp.args.JsonRestore(),
    )
    if opt_state_like is not None:
        items["opt_state"] = ocp.args.StandardRestore(_restore_target(opt_state_like))
    if run_state_like is not None:
        items["run_state"] = ocp.args.StandardRestore(_restore_target(run_state_like))
    try:
        restored = ocp.Checkpointer(ocp.CompositeCheckpointHandler()).restore(
            step_dir.absolute(), args=ocp.args.Composite(**items)
        )
    except Exception as e:  # orbax/tensorstore raise many types; all mean "cannot read this"
        reason = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        raise CheckpointError(f"corrupt or unreadable checkpoint at {step_dir}: {type(e).__name__}: {reason}") from None
    config, meta = restored["config"], restored["meta"]
    if not isinstance(config, dict) or config.get("format") != FORMAT or "network" not in config:
        raise CheckpointError(f"checkpoint at {step_dir} has an unknown config format: {str(config)[:200]}")
    if not isinstance(meta, dict) or "env_steps" not in meta:
        raise CheckpointError(f"checkpoint at {step_dir} has no step count in its meta data")
    params = restored["params"]
    bad = [x for x in jax.tree.leaves(params) if not np.all(np.isfinite(np.asarray(x)))]
    if bad:
        raise CheckpointError(f"checkpoint at {step_dir} holds non-finite parameters")
    return Checkpoint(
        path=step_dir, params=params, config=config, meta=meta, opt_state=restored["opt_state"] if opt_state_like is not None else None,
        run_state=restored["run_state"] if run_state_like is not None else None,
    )


def export(src: str | os.PathLike, dst: str | os.PathLike, extra_meta: dict | None = None) -> Path:
    """Copy the parameters of checkpoint `src` into a fresh run folder `dst` without the
    optimiser and run state (a third of the size or less: what gets committed under checkpoints/), adding
    `extra_meta` (e.g. the command that trained it) to its meta data."""
    source = load(src)
    dst = Path(dst)
    if latest_step_dir(dst) is not None:
        raise CheckpointError(f"{dst} already holds a checkpoint; remove it first")
    meta = dict(source.meta, **(extra_meta or {}))
    config = {k: v for k, v in source.config.items() if k != "format"}
    return save(dst / CKPT_DIR, int(meta["env_steps"]), source.params, config, meta, max_to_keep=1)
