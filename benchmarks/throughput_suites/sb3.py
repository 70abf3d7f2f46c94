"""The stable-baselines3 baseline of benchmarks/throughput.py (suite `sb3`; needs the `sb3` extra,
else its rows are skipped with a note): SB3's `PPO.learn` with a torch copy of the executor
network on the real minigrid, SPEC B4's hyperparameters and 4 epochs; and the same SB3 pipeline on
our task through the Gymnasium adapter (jaxgrid/gymnasium_env.py), the row a Gymnasium user of
jaxgrid would get."""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from benchmarks.throughput_suites.base import SKIPPED, BenchConfig, progress, record, register

# The stable-baselines3 baseline: what a user of the original would run. SB3's PPO with the
# original's pipeline (SPEC B1.4: make_vec_env -> VecTransposeImage -> VecFrameStack(4)) on the
# real `minigrid`, a torch copy of train/network.py and the same hyperparameters (SPEC B4).
# KeyCorridorS4R3 is the registered MiniGrid env nearest ours: 10x10, rooms off a corridor, a
# locked door and its key, a "pick up the <colour> ball" mission that fits 32 tokens, the 7x7
# view; max_steps is set to ours (121) so episodes reset as often.
SB3_ENV = "MiniGrid-KeyCorridorS4R3-v0"
SB3_MAX_STEPS = 121
SB3_VIEW = "occluded, 4 frames"
# The same pipeline on our world, one gymnasium.make(id) per env (DummyVecEnv), the training task's id.
SB3_JAXGRID_VIEW = "see-through, 4 frames, gymnasium_env"
SB3_GRU = {
    "distinct": "GRU per distinct mission",  # as ours: torch.unique over the batch's missions
    "per-sample": "GRU per sample",  # the original's extractor
}


def _sb3_classes():
    """The torch feature extractor and the gymnasium wrappers (imported lazily: optional extra)."""
    import gymnasium as gym
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from torch import nn

    from jaxgrid.missions import MISSION_LENGTH, VOCAB_SIZE, tokenize

    class DictObs(gym.ObservationWrapper):
        """minigrid's obs -> {direction one-hot (4,) uint8, image (7, 7, 3) uint8, mission tokens (32,) uint8}."""

        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Dict({
                "direction": gym.spaces.Box(0, 1, (4,), np.uint8),
                "image": env.observation_space["image"],
                "mission": gym.spaces.Box(0, VOCAB_SIZE - 1, (MISSION_LENGTH,), np.uint8),
            })
            self._tokens: dict[str, np.ndarray] = {}
            self._eye = np.eye(4, dtype=np.uint8)

        def observation(self, obs):
            text = obs["mission"]
            if text not in self._tokens:
                self._tokens[text] = tokenize(text[:MISSION_LENGTH]).astype(np.uint8)
            return {"direction": self._eye[obs["direction"]], "image": obs["image"], "mission": self._tokens[text]}

    class JaxGridDictObs(DictObs):
        """jaxgrid.gymnasium_env's obs -> DictObs's: the tokens are already in the obs; mission_id is dropped."""

        def observation(self, obs):
            return {"direction": self._eye[obs["direction"]], "image": obs["image"],
                    "mission": obs["mission"].astype(np.uint8)}

    class ExecutorExtractor(BaseFeaturesExtractor):
        """train/network.py in torch: image (12, 7, 7) -> conv 2x2 16 -> relu -> maxpool 2 -> conv 32 -> relu
        -> conv 64 -> relu (64); stacked directions (16,) -> linear 16; the newest frame's mission tokens
        -> embedding 32 -> GRU 128 (final state). Features [direction, image, mission] = 208."""

        def __init__(self, observation_space, gru: str = "distinct"):
            super().__init__(observation_space, features_dim=16 + 64 + 128)
            if gru not in SB3_GRU:
                raise ValueError(f"gru must be one of {', '.join(SB3_GRU)}")
            self.distinct = gru == "distinct"
            channels = observation_space["image"].shape[0]
            self.cnn = nn.Sequential(
                nn.Conv2d(channels, 16, 2), nn.ReLU(), nn.MaxPool2d(2),
                nn.Conv2d(16, 32, 2), nn.ReLU(), nn.Conv2d(32, 64, 2), nn.ReLU(), nn.Flatten(),
            )  # fmt: skip
            self.direction = nn.Linear(observation_space["direction"].shape[0], 16)
            self.embed = nn.Embedding(VOCAB_SIZE, 32)
            self.gru = nn.GRU(32, 128, batch_first=True)

        def forward(self, obs):
            tokens = obs["mission"][:, -MISSION_LENGTH:].long()  # frame-stacked: the newest frame is last
            if self.distinct:
                tokens, index = torch.unique(tokens, dim=0, return_inverse=True)
            mission = self.gru(self.embed(tokens))[1][0]
            if self.distinct:
                mission = mission[index]
            return torch.cat([self.direction(obs["direction"]), self.cnn(obs["image"]), mission], dim=1)

    return DictObs, JaxGridDictObs, ExecutorExtractor


def make_sb3_ppo(n_envs: int = 16, n_steps: int = 1024, *, gru: str = "distinct", seed: int = 0, env_id: str = SB3_ENV):
    """SB3 PPO on `env_id` (`SB3_ENV`, or a jaxgrid id through the Gymnasium adapter) with the executor
    network and the original's hyperparameters."""
    import minigrid  # noqa: F401  (registers the envs)
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecTransposeImage
    from torch import nn

    from train.ppo import PPOConfig

    DictObs, JaxGridDictObs, ExecutorExtractor = _sb3_classes()
    d = PPOConfig()
    if env_id.startswith("JaxGrid-"):
        import jaxgrid.gymnasium_env  # noqa: F401  (registers the ids)

        wrapper, env_kwargs = JaxGridDictObs, {}  # max_steps is already ours
    else:
        wrapper, env_kwargs = DictObs, dict(max_steps=SB3_MAX_STEPS)
    # DummyVecEnv: on 2 cores, 16 subprocesses (SubprocVecEnv) only add IPC
    venv = make_vec_env(env_id, n_envs=n_envs, seed=seed, wrapper_class=wrapper, vec_env_cls=DummyVecEnv,
                        env_kwargs=env_kwargs)
    venv = VecFrameStack(VecTransposeImage(venv), 4, channels_order="first")
    policy_kwargs = dict(features_extractor_class=ExecutorExtractor, features_extractor_kwargs=dict(gru=gru),
                         net_arch=dict(pi=list(d.network.hidden), vf=list(d.network.hidden)), activation_fn=nn.Tanh)
    return PPO("MultiInputPolicy", venv, n_steps=n_steps, batch_size=256, n_epochs=d.num_epochs, gamma=d.gamma,
               gae_lambda=d.gae_lambda, clip_range=d.clip_eps, clip_range_vf=d.clip_vf, ent_coef=d.ent_coef,
               vf_coef=d.vf_coef, max_grad_norm=d.max_grad_norm, learning_rate=d.lr_init, policy_kwargs=policy_kwargs,
               device="cpu", seed=seed, verbose=0)


def measure_sb3(n_envs: int = 16, n_steps: int = 1024, updates: int = 1, repeats: int = 3, *, gru: str = "distinct",
                torch_threads: int | None = 1, seed: int = 0, env_id: str = SB3_ENV) -> dict:
    """Env-steps/s of SB3's `model.learn(updates x n_envs x n_steps)`, median over `repeats` calls,
    after an untimed start-up (env and model construction and one first update: compile_s).
    rollout_s / learn_s: the median time per update in `collect_rollouts` / `train`."""
    import torch

    threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    try:
        return _measure_sb3(n_envs, n_steps, updates, repeats, gru, seed, env_id)
    finally:
        torch.set_num_threads(threads)


def _measure_sb3(n_envs, n_steps, updates, repeats, gru, seed, env_id) -> dict:
    import torch

    t0 = time.perf_counter()
    model = make_sb3_ppo(n_envs, n_steps, gru=gru, seed=seed, env_id=env_id)
    phase = {"rollout_s": 0.0, "learn_s": 0.0}

    def timed(name, fn):
        def run(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                phase[name] += time.perf_counter() - t
        return run

    model.collect_rollouts = timed("rollout_s", model.collect_rollouts)  # learn() calls these per update
    model.train = timed("learn_s", model.train)
    samples = n_envs * n_steps
    model.learn(samples)  # start-up: first rollout and update, untimed
    compile_s = time.perf_counter() - t0
    times, per_phase = [], {k: [] for k in phase}
    for _ in range(repeats):
        for k in phase:
            phase[k] = 0.0
        t = time.perf_counter()
        model.learn(updates * samples, reset_num_timesteps=False)
        times.append(time.perf_counter() - t)
        for k in phase:
            per_phase[k].append(phase[k] / updates)
    model.env.close()
    median_s = statistics.median(times)
    med = {k: statistics.median(v) for k, v in per_phase.items()}
    return dict(steps_per_s=updates * samples / median_s, best_steps_per_s=updates * samples / min(times),
                compile_s=compile_s, median_repeat_s=median_s, repeats=repeats, scan_steps=n_steps,
                samples_per_update=samples, minibatch_size=256, num_epochs=model.n_epochs,
                num_minibatches=samples // 256, gru=gru, torch_threads=torch.get_num_threads(), sb3_env=env_id,
                rollout_frac=med["rollout_s"] / max(med["rollout_s"] + med["learn_s"], 1e-12), **med)


@register("sb3")
def sb3_suite(cfg: BenchConfig) -> list[dict]:
    """stable-baselines3 PPO on the original minigrid, one row per mission-GRU variant; then, with
    `cfg.sb3_on_jaxgrid`, the first variant on our training task (`cfg.ppo_task`) through the Gymnasium adapter."""
    from jaxgrid.registry import id_for

    jaxgrid_id = id_for(cfg.ppo_task)
    runs = [(SB3_ENV, gru, SB3_VIEW) for gru in cfg.sb3_variants]
    if cfg.sb3_on_jaxgrid:
        runs.append((jaxgrid_id, cfg.sb3_variants[0], SB3_JAXGRID_VIEW))

    def name(env_id, gru):
        if env_id == jaxgrid_id:
            return f"SB3 PPO, torch, {SB3_GRU[gru]} ({env_id})"  # the view column says "gymnasium_env"
        return f"SB3 PPO, torch, {SB3_GRU[gru]} ({env_id.removeprefix('MiniGrid-').removesuffix('-v0')})"

    try:
        import gymnasium  # noqa: F401
        import minigrid  # noqa: F401
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401

        import train.ppo  # noqa: F401
    except ImportError as err:
        print(f"note: the SB3 baseline is skipped ({err.name} is not installed: pip install -e '.[sb3]')",
              file=sys.stderr, flush=True)
        return [record("sb3", name(e, g), view, cfg.sb3_envs, status=SKIPPED, sb3_env=e) for e, g, view in runs]
    rows = []
    for env_id, gru, view in runs:
        try:
            result = measure_sb3(cfg.sb3_envs, cfg.sb3_n_steps, cfg.sb3_updates, cfg.sb3_repeats, gru=gru,
                                 torch_threads=cfg.sb3_torch_threads, seed=cfg.seed, env_id=env_id)
            rows.append(record("sb3", name(env_id, gru), view, cfg.sb3_envs, **result))
        except Exception as err:
            rows.append(record("sb3", name(env_id, gru), view, cfg.sb3_envs, sb3_env=env_id,
                               status=f"error: {type(err).__name__}: {err}"))
        progress(rows[-1])
    return rows
