"""Data parallel PPO: the update on a 2-device mesh (envs and minibatches sharded, parameters
replicated, the mission GRU split into one group of missions per device) equals the update on one
device, up to floating-point reduction order. Runs in a
subprocess because the host device count is fixed when JAX starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from tiny_nets import TINY_NET

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    from train.network import NetworkConfig
    from train.ppo import PPOConfig, make_mesh, make_update

    assert len(jax.devices()) == 2, jax.devices()
    # toggle: 12 missions, so the mission GRU runs in one group of them per device; tests/tiny_nets.py's network
    # (the sharding does not depend on the layer sizes, the compile time does), as JSON in argv
    net = NetworkConfig.from_dict(json.loads(sys.argv[1]))
    cfg = PPOConfig(task="toggle", room_counts=(1,), num_envs=64, num_steps=8, num_minibatches=2,
                    pool_size=128, pool_refresh=16, seed=3, network=net)
    one, two = make_update(cfg, make_mesh(1)), make_update(cfg, make_mesh(2))
    # the pool is filled by the jitted refresh, whose layout generation is split over the mesh
    pools = [jax.device_get(fns.init_runner(jax.random.key(0)).pool) for fns in (one, two)]
    pool_equal = all(np.array_equal(x, y) for x, y in zip(*(jax.tree.leaves(p) for p in pools)))
    results = {}
    for name, fns in (("two", two), ("one", one)):
        start = one.init_runner(jax.random.key(0))  # the same pool and env batch for both (deterministic)
        start_params = jax.device_get(start.params)
        runner = jax.device_put(start, fns.shardings(start))
        runner, metrics = fns.run_updates(runner, 2)
        env_sharding = runner.env.env.grid.sharding
        results[name] = jax.device_get((runner.params, runner.opt_state, runner.env, metrics))
        results[name + "_spec"] = (str(env_sharding.spec), len(env_sharding.device_set),
                                   str(runner.params["actor"]["Dense_0"]["kernel"].sharding.spec))
    # the 2-device rollout places the mission GRU's two groups of node inputs (2, N, E) over the mesh
    jaxpr = jax.make_jaxpr(two.rollout)(two.init_runner(jax.random.key(0))).jaxpr
    grouped = any(e.primitive.name == "sharding_constraint" and e.invars[0].aval.shape[:1] == (2,)
                  and e.invars[0].aval.ndim == 3 and e.invars[0].aval.shape[-1] == cfg.network.embed_dim
                  for e in jaxpr.eqns)
    (p1, o1, e1, m1), (p2, o2, e2, m2) = results["one"], results["two"]
    diff = lambda a, b: max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    print(json.dumps(dict(
        spec_one=results["one_spec"], spec_two=results["two_spec"],
        params=diff(p1, p2), opt=diff(o1, o2),
        pool_equal=pool_equal, grouped=grouped,
        env_equal=all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(e1), jax.tree.leaves(e2))),
        metrics={k: [float(m1[k][-1]), float(m2[k][-1])] for k in m1},
        moved=diff(p1, start_params),
    )))
    """
)


@pytest.mark.slow
def test_two_device_update_equals_one_device():
    # the session's fast-compiling XLA flags (conftest.py; both runs use them, so the comparison is fair), plus 2
    # devices; the persistent compilation cache makes reruns start in seconds
    flags = f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=str(ROOT))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "jax-tests"))
    args = [sys.executable, "-c", SCRIPT, json.dumps(TINY_NET.to_dict())]
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["spec_two"] == ["P('data',)", 2, "P()"]  # envs split, params replicated
    assert r["pool_equal"]  # the split layout generation makes the same layouts
    assert r["grouped"]  # the mission GRU runs one group of missions per device
    assert r["env_equal"]  # same actions, so the same trajectories, layouts and pool rows
    assert r["moved"] > 1e-3  # the two updates did change the parameters...
    assert r["params"] < 1e-4 and r["opt"] < 1e-4, r  # ...identically up to reduction order
    for k, (a, b) in r["metrics"].items():
        assert abs(a - b) <= 1e-4 * max(1.0, abs(a)), (k, a, b)
