"""Exact resume, the checkpoint side: the run state (envs, layout pool, key, episode statistics) is
its own checksummed item that only `--resume` reads, and on 2 devices it comes back unchanged and
sharded as the loop runs it. The training runs (resumed == uninterrupted bit for bit, the
learning-rate position, a checkpoint without run state) are in tests/test_ppo_train.py, where
they share the compiled update of its tiny run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from train import checkpoint as ckpt
from train import ppo

ROOT = Path(__file__).resolve().parent.parent
CFG = ppo.PPOConfig(task="toggle", num_envs=64, num_steps=8, num_minibatches=2)


@pytest.fixture(scope="module")
def state():
    """Small stand-ins (the checkpoint does not look inside them): params and a run state's shape."""
    params = dict(dense=dict(kernel=np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4)))
    run_state = dict(env=dict(grid=np.arange(64 * 12, dtype=np.uint8).reshape(64, 12)),
                     key=np.asarray(jax.random.key_data(jax.random.key(7))), ep_return=np.linspace(0, 1, 64, dtype=np.float32))  # fmt: skip
    return params, run_state


def save(run: Path, state, step: int = 4096, with_run_state: bool = True) -> Path:
    params, run_state = state
    config = dict(network=CFG.network.to_dict(), ppo=CFG.to_dict(), task=CFG.task)
    meta = dict(update=step // CFG.batch_size, key=[0, 1], wall_s=1.0)
    return ckpt.save(run / ckpt.CKPT_DIR, step, params, config, meta, run_state=run_state if with_run_state else None)


def like(tree):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def flip_bit(step_dir: Path, item: str) -> str:
    target = max((p for p in (step_dir / item).rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x10
    target.write_bytes(bytes(data))
    return target.relative_to(step_dir).as_posix()


def test_the_run_state_round_trips_and_only_resume_reads_it(tmp_path, state):
    run_state = state[1]
    step_dir = save(tmp_path / "run", state)
    back = ckpt.load(step_dir, run_state_like=like(run_state))
    assert jax.tree.structure(back.run_state) == jax.tree.structure(run_state)
    for x, y in zip(jax.tree.leaves(back.run_state), jax.tree.leaves(run_state)):
        np.testing.assert_array_equal(np.asarray(x), y)
    assert ckpt.load(step_dir).run_state is None  # a model load does not read it
    # a step saved before run states existed: None, and --resume restarts the envs
    assert ckpt.load(save(tmp_path / "old", state, with_run_state=False), run_state_like=like(run_state)).run_state is None
    # exported (committed) models leave it behind
    exported = ckpt.export(step_dir, tmp_path / "exported")
    assert not (exported / "run_state").exists()


def test_a_bit_flip_in_the_run_state_is_caught_and_resume_falls_back(tmp_path, state):
    run = tmp_path / "run"
    save(run, state, 4096)
    newer = save(run, state, 8192)
    bad = flip_bit(newer, "run_state")
    assert bad.startswith("run_state/")
    with pytest.raises(ckpt.CheckpointError, match=f"{bad} fails its SHA-256 checksum"):
        ckpt.load(newer, run_state_like=like(state[1]))
    assert ckpt.load(newer).meta["env_steps"] == 8192  # the parameters alone are intact
    assert ckpt.resume_step_dir(run).name == "4096"


TWO_DEVICES = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import jax, numpy as np
    from train import distributed
    from train.ppo import PPO, PPOConfig, make_mesh, make_update
    from train.ppo_update import runner_state
    from train.run_folder import RunFolder
    from train.update_loop import _resume, _save

    assert jax.device_count() == 2
    cfg = PPOConfig(task="goto_goal", room_counts=(1,), num_envs=32, num_steps=8, num_minibatches=2, pool_size=64,
                    pool_refresh=16)
    fns = make_update(cfg, make_mesh())
    saved = fns.init_runner(jax.random.key(3))
    saved = distributed.put(saved, fns.shardings(saved)).replace(update=np.int32(5))  # as the loop runs it
    out, quiet = Path(sys.argv[1]), lambda line: None
    _save(PPO, out, cfg, saved, 1.0)
    runner, start, _ = _resume(cfg, fns, RunFolder(out, "[t]", log=quiet), quiet)
    placed = {name: (str(getattr(x.sharding, "spec", type(x.sharding).__name__)), len(x.sharding.device_set))
              for name, x in (("env", runner.env.env.grid), ("ep_return", runner.ep_return), ("pool", runner.pool.states.grid))}
    same_sharding = all(x.sharding.is_equivalent_to(sh, x.ndim) for x, sh in
                        zip(jax.tree.leaves(runner_state(runner)), jax.tree.leaves(runner_state(fns.shardings(saved)))))
    equal = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                zip(jax.tree.leaves(runner_state(runner)) + jax.tree.leaves((runner.params, runner.opt_state)),
                    jax.tree.leaves(runner_state(saved)) + jax.tree.leaves((saved.params, saved.opt_state))))
    print(json.dumps(dict(start=start, placed=placed, same_sharding=same_sharding, equal=equal)))
    """
)


@pytest.mark.slow
def test_a_two_device_run_state_is_restored_into_its_shardings(tmp_path):
    # the loop runs the env-axis leaves split over the mesh; the restore must put each shard back on
    # its device (the continuation itself is compared bit for bit on one device in test_ppo_train.py)
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-c", TWO_DEVICES, str(tmp_path / "run")], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["start"] == 5
    assert r["placed"] == {"env": ["P('data',)", 2], "ep_return": ["P('data',)", 2], "pool": ["P()", 2]}
    assert r["same_sharding"] and r["equal"]
