"""The training suites of benchmarks/throughput.py: our PPO update (`ppo`) and a population of
PPO agents (`pbt`), in env-steps/s.

On a CPU the suites want one host device per core, as train/ppo.py is run there; XLA reads
the device count at start-up, so when this process has fewer devices a suite runs in a child
process of benchmarks/throughput.py with `--xla_force_host_platform_device_count` set
(`run_in_child`, `child_main`), and the env rows keep their one device.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax

from benchmarks.throughput_suites.base import SKIPPED, SUITES, BenchConfig, progress, record, register

PPO_VIEW = "see-through, 4 frames"
PPO_CHILD_ENV = "JAXGRID_THROUGHPUT_PPO_CHILD"
SCRIPT = Path(__file__).resolve().parents[1] / "throughput.py"


# --- our PPO -------------------------------------------------------------------------------


def measure_ppo(num_envs: int, num_steps: int = 16, updates: int = 3, *, task: str = "all", num_epochs: int = 4,
                num_minibatches: int = 4, pool_size: int = 4096, num_devices: int = 1, seed: int = 0,
                network=None, room_counts: tuple[int, ...] | None = None) -> dict:
    """Our PPO (train/ppo.py's `make_update`: the paper's network, SPEC B4 hyperparameters)
    at `num_envs` x `num_steps` samples per update, timed phase by phase with train/ppo_timing.py:
    after an untimed compile-and-warm-up update, `updates` timed updates of rollout (env steps +
    inference + bootstrap + GAE), learn (epochs x minibatches of Adam steps) and the pool refresh
    (256 fresh layouts; the training loop does it after every update); the record holds each
    phase's median and steps_per_s = samples per update / the sum of the medians. compile_s is
    the start-up: the layout pool, the runner and the compiles of all three phases.

    num_devices > 1 shards envs and minibatches over a mesh as `train` does (needs that
    many devices, e.g. XLA_FLAGS=--xla_force_host_platform_device_count=2 set before jax starts).
    `network` (a NetworkConfig) and `room_counts` are for the smoke test.
    """
    from train.ppo import PPOConfig, make_mesh, make_update
    from train.ppo_timing import compile_phases, median_phases, timed_update

    extra = {} if network is None else {"network": network}
    cfg = PPOConfig(task=task, num_envs=num_envs, num_steps=num_steps, num_epochs=num_epochs,
                    num_minibatches=num_minibatches, pool_size=pool_size, pool_refresh=min(256, pool_size),
                    seed=seed, room_counts=room_counts, **extra)
    mesh = make_mesh(num_devices) if num_devices > 1 else None
    fns = make_update(cfg, mesh)
    t0 = time.perf_counter()
    runner = fns.init_runner(jax.random.key(seed))
    if mesh is not None:
        runner = jax.device_put(runner, fns.shardings(runner))
    rollout, learn, runner = compile_phases(fns, runner)
    compile_s = time.perf_counter() - t0
    samples = []
    for _ in range(updates):
        runner, phases = timed_update(fns, rollout, learn, runner)
        samples.append(phases)
    med = median_phases(samples)
    update_s = med.pop("update_s")
    return dict(steps_per_s=cfg.batch_size / update_s, compile_s=compile_s, median_repeat_s=update_s, repeats=updates,
                scan_steps=num_steps, samples_per_update=cfg.batch_size, minibatch_size=cfg.minibatch_size,
                num_epochs=num_epochs, num_minibatches=num_minibatches, task=task, devices=num_devices,
                rollout_frac=med["rollout_s"] / update_s, **med)


def _ppo_runs(cfg: BenchConfig) -> list[tuple[str, int]]:
    """(task, env count) of every PPO row: the main task at each count, the extra tasks at the first."""
    return [(cfg.ppo_task, n) for n in cfg.ppo_envs] + [(t, cfg.ppo_envs[0]) for t in cfg.ppo_extra_tasks]


def _ppo_name(task: str, devices: int = 1) -> str:
    return f"ours: jax PPO, task {task}, {devices} device{'s' if devices > 1 else ''}"


@register("ppo")
def ppo_suite(cfg: BenchConfig) -> list[dict]:
    """Our PPO training env-steps/s and its rollout/learn split, at each of cfg.ppo_envs."""
    try:
        import train.ppo  # noqa: F401
    except ImportError:  # the `train` extra
        return [record("ppo", _ppo_name(task), PPO_VIEW, n, status=SKIPPED) for task, n in _ppo_runs(cfg)]
    want, in_child = _devices(cfg)
    if in_child:
        return run_in_child(cfg, want)
    rows = []
    for task, n in _ppo_runs(cfg):
        n_dev = want if n % want == 0 and (n * cfg.ppo_steps // 4) % want == 0 else 1
        try:
            result = measure_ppo(n, cfg.ppo_steps, cfg.ppo_updates, task=task, pool_size=cfg.ppo_pool_size,
                                 num_devices=n_dev, seed=cfg.seed)
            rows.append(record("ppo", _ppo_name(task, n_dev), PPO_VIEW, n, **result))  # result names its task
        except Exception as err:
            rows.append(record("ppo", _ppo_name(task, n_dev), PPO_VIEW, n, task=task,
                               status=f"error: {type(err).__name__}: {err}"))
        progress(rows[-1])
    return rows


# --- a population of PPO agents ------------------------------------------------------------


def measure_population(population: int, num_envs: int, num_steps: int = 16, updates: int = 3, *, task: str = "all",
                       pool_size: int = 256, num_devices: int = 1, seed: int = 0, network=None, room_counts=None,
                       num_epochs: int = 4, num_minibatches: int = 4) -> dict:
    """Env-steps/s summed over a population of `population` PPO agents (train/pbt.py's jitted
    step: every agent's update, vmapped, then every agent's pool refresh), median over
    `updates` timed steps after an untimed compile-and-warm-up one; agents sharded over
    `num_devices`. Per agent: num_envs x num_steps samples, 4 epochs x 4 minibatches.
    `network` and `room_counts` are for the smoke test."""
    from train import distributed, pbt
    from train.ppo import PPOConfig, make_mesh

    extra = {} if network is None else {"network": network}
    agent = PPOConfig(task=task, num_envs=num_envs, num_steps=num_steps, num_epochs=num_epochs,
                      num_minibatches=num_minibatches, pool_size=pool_size, pool_refresh=min(256, pool_size), seed=seed,
                      room_counts=room_counts, **extra)
    pop = pbt.Population(pbt.PBTConfig(agent, population=population), make_mesh(num_devices))
    t0 = time.perf_counter()
    runners = pop.init_runners(jax.random.key(seed))
    hps = distributed.put(pbt.initial_hparams(jax.random.key(seed + 1), population, agent), pop.agent_axis)
    runners, _ = jax.block_until_ready(pop.step(runners, hps))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(updates):
        t = time.perf_counter()
        runners, _ = jax.block_until_ready(pop.step(runners, hps))
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    samples = population * agent.batch_size
    return dict(steps_per_s=samples / med, compile_s=compile_s, median_repeat_s=med, repeats=updates, scan_steps=num_steps,
                samples_per_update=samples, population=population, devices=num_devices, task=task)


def _pbt_name(cfg: BenchConfig, population: int, devices: int) -> str:
    return f"ours: jax PBT, {population} agent{'s' if population > 1 else ''}, {devices} device{'s' if devices > 1 else ''}"


@register("pbt")
def pbt_suite(cfg: BenchConfig) -> list[dict]:
    """Population throughput (env-steps/s summed over the agents) at each of cfg.pbt_populations."""
    try:
        import train.pbt  # noqa: F401
    except ImportError:  # the `train` extra
        return [record("pbt", _pbt_name(cfg, p, 1), PPO_VIEW, cfg.pbt_envs, status=SKIPPED) for p in cfg.pbt_populations]
    want, in_child = _devices(cfg)
    if in_child:
        return run_in_child(cfg, want, suite="pbt")
    runs = [(p, want if p % want == 0 else 1) for p in cfg.pbt_populations]
    if cfg.pbt_single_device and want > 1 and (cfg.pbt_single_device, want) in runs:
        runs.insert(runs.index((cfg.pbt_single_device, want)), (cfg.pbt_single_device, 1))
    rows = []
    for population, n_dev in runs:
        name = _pbt_name(cfg, population, n_dev)
        try:
            result = measure_population(population, cfg.pbt_envs, cfg.ppo_steps, cfg.pbt_updates, task=cfg.ppo_task,
                                        pool_size=min(cfg.ppo_pool_size, 1024), num_devices=n_dev, seed=cfg.seed)
            rows.append(record("pbt", name, PPO_VIEW, cfg.pbt_envs, **result))
        except Exception as err:
            rows.append(record("pbt", name, PPO_VIEW, cfg.pbt_envs, status=f"error: {type(err).__name__}: {err}"))
        progress(rows[-1])
    return rows


# --- devices and the child process ---------------------------------------------------------


def _devices(cfg: BenchConfig) -> tuple[int, bool]:
    """(host devices for the training rows, whether the suite must run in a child process to have them)."""
    want = cfg.ppo_devices
    if want is None:
        want = (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1
    if want <= len(jax.devices()):
        return want, False
    if jax.default_backend() == "cpu" and not os.environ.get(PPO_CHILD_ENV):
        return want, True
    return len(jax.devices()), False


def run_in_child(cfg: BenchConfig, devices: int, suite: str = "ppo") -> list[dict]:
    """A training suite in a child process whose jax has `devices` host devices (XLA reads the flag at start)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env[PPO_CHILD_ENV] = "1"  # no grandchild, whatever devices the child gets
    config = json.dumps(dict(dataclasses.asdict(cfg), ppo_devices=devices))
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "ppo.json")
        cmd = [sys.executable, str(SCRIPT), "--ppo-child", out, config, str(os.getpid()), suite]
        proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL)  # its progress lines (stderr) pass through
        if proc.returncode == 0 and os.path.exists(out):
            with open(out) as f:
                return json.load(f)
    status = f"error: the {devices}-device child process exited with {proc.returncode}"
    if suite == "pbt":
        return [record("pbt", _pbt_name(cfg, p, devices), PPO_VIEW, cfg.pbt_envs, status=status) for p in cfg.pbt_populations]
    return [record("ppo", _ppo_name(task, devices), PPO_VIEW, n, status=status) for task, n in _ppo_runs(cfg)]


def child_main(argv: list[str]) -> list[dict]:
    """In the child: `--ppo-child OUT CONFIG_JSON PARENT_PID [SUITE]` runs the suite and writes its rows to OUT."""
    threading.Thread(target=_exit_when_orphaned, args=(int(argv[3]),), daemon=True).start()
    rows = SUITES[argv[4] if len(argv) > 4 else "ppo"](_config_from_json(argv[2]))
    with open(argv[1], "w") as f:
        json.dump(rows, f)
    return rows


def _exit_when_orphaned(parent: int) -> None:
    """In the child: end it if the parent dies (e.g. killed by a timeout), rather than run on alone."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _config_from_json(text: str) -> BenchConfig:
    return BenchConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(text).items()})
