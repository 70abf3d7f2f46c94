"""Population-based training: exploit copies exactly, explore stays in the search space,
PB2's proposal follows the data, a population on 2 devices equals one device, and a
2-process `jax.distributed` launch completes a run."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tiny_nets import TINY_NET, TINY_NET_FLAGS

from train import pbt, ppo
from train.pbt import CONTINUOUS, SEARCH_SPACE, Choice, Range
from train.ppo import HYPER_FIELDS, Hyperparams, PPOConfig

ROOT = Path(__file__).resolve().parent.parent
# the session's fast-compiling XLA flags (conftest.py); results are compared within one setting
FAST_XLA = os.environ["XLA_FLAGS"]


def _in_space(hps: Hyperparams):
    for name in HYPER_FIELDS:
        dim, x = SEARCH_SPACE[name], np.asarray(getattr(hps, name))
        if isinstance(dim, Range):
            assert np.all((x >= np.float32(dim.low)) & (x <= np.float32(dim.high))), (name, x)
        else:
            assert np.all(np.isin(x, np.asarray(dim.values, x.dtype))), (name, x)


def _fake_runners(n: int):
    """A Runner whose agents are told apart by their values (only the fields exploit touches matter)."""
    a = jnp.arange(n, dtype=jnp.float32)
    return ppo.Runner(
        params={"w": a[:, None] * jnp.ones((n, 3)), "b": 10 + a}, opt_state=({"mu": -a}, jnp.arange(n)),
        env=None, pool=None, key=jax.random.split(jax.random.key(0), n), ep_return=a, ep_length=jnp.arange(n),
        recent_return=jnp.ones((n, 4)), recent_length=jnp.ones((n, 4), jnp.int32), recent_count=jnp.full(n, 4),
        update=jnp.zeros(n, jnp.int32),
    )  # fmt: skip


def test_initial_population_starts_agent_0_on_the_defaults_and_draws_the_rest_from_the_space():
    cfg = PPOConfig()
    hps = pbt.initial_hparams(jax.random.key(1), 16, cfg)
    _in_space(jax.tree.map(lambda x: x[1:], hps))
    for name in HYPER_FIELDS:
        assert np.asarray(getattr(hps, name))[0] == pytest.approx(getattr(cfg, name), rel=1e-6)
    assert len(np.unique(np.asarray(hps.lr_init))) == 16
    lr = np.log10(np.asarray(hps.lr_init[1:]))  # log-uniform over 1e-6..1e-2: spread over the decades
    assert lr.min() < -4.5 and lr.max() > -3.5


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([2, 3, 7, 12]))
def test_exploit_copies_a_top_agent_exactly(seed, n):
    scores = jax.random.permutation(jax.random.key(seed), n).astype(jnp.float32)  # distinct
    k = max(1, n // 4)
    source, replaced = pbt.select_donors(jax.random.key(seed + 1), scores, k)
    source, replaced, s = np.asarray(source), np.asarray(replaced), np.asarray(scores)
    order = np.argsort(s)
    assert set(np.flatnonzero(replaced)) == set(order[:k])  # the k worst are replaced
    assert set(source[replaced]) <= set(order[-k:])  # by some of the k best
    assert np.array_equal(source[~replaced], np.flatnonzero(~replaced))  # the rest keep themselves

    runners = _fake_runners(n)
    hps = pbt.sample_hparams(jax.random.key(seed), n)
    new, new_hps = pbt.copy_agents(runners, hps, jnp.asarray(source), jnp.asarray(replaced))
    for a in range(n):
        src = source[a]
        for before, after in zip(jax.tree.leaves((runners.params, runners.opt_state, hps)),
                                 jax.tree.leaves((new.params, new.opt_state, new_hps))):  # fmt: skip
            assert np.array_equal(np.asarray(after)[a], np.asarray(before)[src])
    # envs stay with their agent; a replaced agent's score restarts
    assert np.array_equal(np.asarray(new.ep_return), np.asarray(runners.ep_return))
    assert np.array_equal(np.asarray(new.recent_count), np.where(replaced, 0, 4))


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), resample_p=st.sampled_from([0.0, 0.25, 1.0]))
def test_perturb_stays_in_bounds_and_leaves_unmasked_agents_alone(seed, resample_p):
    n = 12
    hps = pbt.sample_hparams(jax.random.key(seed), n)
    mask = jnp.arange(n) % 2 == 0
    new = pbt.perturb(jax.random.key(seed + 7), hps, mask, resample_p=resample_p)
    _in_space(new)
    for name in HYPER_FIELDS:
        old, x = np.asarray(getattr(hps, name)), np.asarray(getattr(new, name))
        assert np.array_equal(x[1::2], old[1::2])  # unmasked
        if resample_p == 0.0:
            if isinstance(SEARCH_SPACE[name], Choice):
                assert np.array_equal(x, old)
            else:  # a factor of 0.8 or 1.25, clipped to the range
                dim = SEARCH_SPACE[name]
                options = np.stack([np.clip(old * f, dim.low, dim.high) for f in (0.8, 1.25)])
                assert np.all(np.isclose(x[::2], options[:, ::2], rtol=1e-6).any(0)), name


@pytest.mark.slow
def test_pb2_proposal_stays_in_bounds_and_follows_the_gains():
    pytest.importorskip("sklearn")  # the `pbt` extra
    rng = np.random.default_rng(0)
    history = []
    for t in range(1, 5):  # the gain peaks at lr_init = 1e-3 (unit position 0.75), flat in the rest
        for _ in range(8):
            hp = {n: pbt._from_unit(n, rng.uniform()) for n in CONTINUOUS}
            gain = -((pbt._unit("lr_init", hp["lr_init"]) - 0.75) ** 2)
            history.append(dict(t=t * 1000, hp=hp, gain=float(gain)))
    picks = pbt.pb2_propose(history, 5000, 3, np.random.default_rng(1), kappa=0.0)
    assert len(picks) == 3
    for pick in picks:
        for n, v in pick.items():
            assert SEARCH_SPACE[n].low <= v <= SEARCH_SPACE[n].high
    assert abs(pbt._unit("lr_init", picks[0]["lr_init"]) - 0.75) < 0.15


def test_bad_population_settings_give_clear_errors():
    assert pbt.main(["--task", "goto_goal", "--population", "1", "--out", "/nonexistent/pbt"]) == 2
    with pytest.raises(ValueError, match="unknown proposal"):
        pbt.PBTConfig(PPOConfig(), proposal="grid")
    assert pbt.main(["--task", "goto_goal", "--out", "/nonexistent/pbt", "--resume"]) == 2


# --- the population on several devices and processes (subprocesses: the device count is fixed at start-up)

TINY = dict(task="goto_goal", room_counts=(1,), num_envs=8, num_steps=8, num_epochs=1, num_minibatches=2,
            pool_size=32, pool_refresh=16, total_steps=8 * 8 * 6, seed=5)  # fmt: skip

EQUALITY = textwrap.dedent(
    f"""
    import json, tempfile
    import jax, numpy as np
    from train import pbt
    from train.network import NetworkConfig
    from train.ppo import PPOConfig

    assert len(jax.devices()) == 2, jax.devices()
    cfg = pbt.PBTConfig(PPOConfig(**{TINY!r}, network={TINY_NET!r}), population=2, interval=3)
    out = {{}}
    for devices in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            out[devices] = pbt.train_population(cfg, d, num_devices=devices, log=lambda *_: None)
            from train import checkpoint as ckpt
            out[devices]["params"] = jax.device_get(ckpt.load(d + "/best").params)
            out[devices]["rows"] = open(d + "/population.csv").read().splitlines()
    diff = max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
               for a, b in zip(jax.tree.leaves(out[1]["params"]), jax.tree.leaves(out[2]["params"])))
    print(json.dumps(dict(diff=diff, rows=[len(out[1]["rows"]), len(out[2]["rows"])],
                          donors=[[r.split(",")[6] for r in out[k]["rows"][1:]] for k in (1, 2)],
                          best=[out[1]["best_agent"], out[2]["best_agent"]],
                          scores=[out[1]["best_score"], out[2]["best_score"]])))
    """
)


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "jax-tests"))
    return env


@pytest.mark.slow
def test_population_of_two_on_two_devices_equals_one_device():
    env = _env(XLA_FLAGS=f"--xla_force_host_platform_device_count=2 {FAST_XLA}")
    proc = subprocess.run([sys.executable, "-c", EQUALITY], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["rows"] == [1 + 2 * 2, 1 + 2 * 2]  # initial + one exploit round, 2 agents each
    assert r["donors"][0] == r["donors"][1] and r["best"][0] == r["best"][1]
    assert r["scores"][0] == pytest.approx(r["scores"][1], abs=1e-6)
    assert r["diff"] < 1e-4  # up to floating-point reduction order


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_distributed_launch_completes_a_tiny_run(tmp_path):
    port = _free_port()
    args = [sys.executable, "train/pbt.py", "--task", "goto_goal", "--rooms", "1", "--population", "2",
            "--num-envs", "8", "--num-steps", "8", "--epochs", "1", "--minibatches", "2", "--pool-size", "32",
            "--steps", str(2 * 8 * 8 * 4), "--interval", "2", "--out", str(tmp_path / "run"),
            "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", *TINY_NET_FLAGS]  # fmt: skip
    env = _env(XLA_FLAGS=FAST_XLA)
    procs = [subprocess.Popen(args + ["--process-id", str(i)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]  # fmt: skip
    try:
        outs = [p.communicate(timeout=600) for p in procs]
    finally:  # a timeout or a failed first process must not leave the other one waiting on its coordinator
        for p in procs:
            p.kill()
            p.wait()
    for p, (stdout, stderr) in zip(procs, outs):
        assert p.returncode == 0, stderr[-3000:]
    assert "2 device(s) in 2 process(es)" in outs[0][0]  # one CPU device per process, one mesh over both
    assert "[pbt" not in outs[1][0]  # only process 0 logs (gloo prints its own connection line)
    best = json.loads((tmp_path / "run" / "best_hparams.json").read_text())
    assert set(best) == set(HYPER_FIELDS)
    rows = (tmp_path / "run" / "population.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2  # header, the initial population, one exploit round
