"""jaxgrid through Gymnasium: every id of `jaxgrid.registered_environments()`, registered on import.

    import gymnasium, jaxgrid.gymnasium_env
    env = gymnasium.make("JaxGrid-GoToGoal-R1-v0", render_mode="rgb_array")      # one env
    envs = gymnasium.make_vec("JaxGrid-All-v0", num_envs=16)                     # one jitted, vmapped step

`gymnasium.make("jaxgrid.gymnasium_env:JaxGrid-All-v0")` does the import itself. (Gymnasium 1.x loads no
plugin entry points, so importing this module is the registration.) Keyword arguments of `make` /
`make_vec` other than `render_mode` override `EnvParams` fields, as in `jaxgrid.make`.

Observations are dicts of NumPy arrays with the fields of `jaxgrid.Observation`: image (7, 7, 3) uint8
in MiniGrid's encoding, direction and mission_id (Discrete), mission (32,) int32 tokens. The single env
ends an episode and waits for `reset`; the vector env starts the next one in the same step
(`AutoresetMode.SAME_STEP`, the last obs in `infos["final_obs"]`). gymnasium is imported here only: it is
an optional extra (`pip install -e '.[gym]'`), and the rest of jaxgrid never imports this module.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from jaxgrid import spaces
from jaxgrid.constants import NUM_ACTIONS, VIEW_SIZE
from jaxgrid.functional_env import check_action, reset_obs_first, step_auto_reset, step_transition
from jaxgrid.missions import MISSION_LENGTH
from jaxgrid.registry import make, registered_environments
from jaxgrid.render import render
from jaxgrid.state import EnvState, Observation

METADATA = {"render_modes": ["rgb_array"], "render_fps": 8}
INFO_KEYS = ("subtask_success", "done_action", "reached_goal")


def gymnasium_space(space):
    """The `gymnasium.spaces` twin of a `jaxgrid.spaces` space."""
    if isinstance(space, spaces.Discrete):
        return gym.spaces.Discrete(space.n)
    if isinstance(space, spaces.Box):
        return gym.spaces.Box(space.low, space.high, space.shape, space.dtype)
    if isinstance(space, spaces.Dict):
        return gym.spaces.Dict({name: gymnasium_space(sub) for name, sub in space.spaces.items()})
    raise TypeError(f"no Gymnasium space for {type(space).__name__}")


# --- one host transfer per call ---------------------------------------------------------------
# Everything a step hands to the host is packed, on the device, into one int32 row per env (floats
# bit-cast): one transfer of one array costs a fraction of one per field, the largest part of a step's
# time outside the jitted call (docs/PERFORMANCE.md, "The Gymnasium adapter's step").

IMAGE_SIZE = VIEW_SIZE * VIEW_SIZE * 3
OBS_COLUMNS = IMAGE_SIZE + 1 + MISSION_LENGTH + 1  # image, direction, mission tokens, mission id


def _obs_columns(obs: Observation) -> jax.Array:
    lead = obs.direction.shape
    return jnp.concatenate([obs.image.reshape(lead + (IMAGE_SIZE,)).astype(jnp.int32), obs.direction[..., None],
                            obs.mission, obs.mission_id[..., None]], axis=-1)


def _step_columns(obs: Observation, reward, info) -> jax.Array:
    """(..., OBS_COLUMNS + 2 + len(INFO_KEYS) + 1): obs, terminated, truncated, the info flags, reward."""
    flags = [info[k] for k in ("terminated", "truncated", *INFO_KEYS)]
    reward_bits = jax.lax.bitcast_convert_type(reward.astype(jnp.float32), jnp.int32)
    return jnp.concatenate([_obs_columns(obs), jnp.stack([*flags, reward_bits], axis=-1).astype(jnp.int32)], axis=-1)


def _obs_from_columns(columns: np.ndarray) -> dict[str, np.ndarray]:
    """A fresh NumPy obs dict from `_obs_columns`' layout; Discrete fields as int64 (one env: np.int64 scalars),
    as Gymnasium wants."""
    lead = columns.shape[:-1]
    image, rest = columns[..., :IMAGE_SIZE], columns[..., IMAGE_SIZE:]
    return {"image": image.astype(np.uint8).reshape(lead + (VIEW_SIZE, VIEW_SIZE, 3)),
            "direction": rest[..., 0].astype(np.int64)[()],
            "mission": rest[..., 1:1 + MISSION_LENGTH].copy(),
            "mission_id": rest[..., 1 + MISSION_LENGTH].astype(np.int64)[()]}


def _step_from_columns(columns: np.ndarray):
    """(obs dict, reward float32, terminated, truncated, {info flag: bool array}) from `_step_columns`' layout."""
    flags = columns[..., OBS_COLUMNS:-1].astype(bool)
    reward = columns[..., -1:].view(np.float32)[..., 0].copy()
    return (_obs_from_columns(columns[..., :OBS_COLUMNS]), reward, flags[..., 0], flags[..., 1],
            {k: flags[..., 2 + i] for i, k in enumerate(INFO_KEYS)})


def _seed_key(seed: int | None, np_random: np.random.Generator) -> jax.Array:
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise TypeError(f"seed must be an int or None, got {seed!r}")
    return jax.random.key(int(np_random.integers(2**32)) if seed is None else int(seed))


class GymnasiumEnv(gym.Env):
    """One jaxgrid env as a `gymnasium.Env`: reset(seed) -> obs dict, step(action) -> the five-tuple.

    A seed fixes the JAX key that every later reset of the episode stream splits; `state` is the current
    `EnvState` (e.g. for `jaxgrid.describe`). Each call is one jitted program shared by every instance of
    the same id and overrides."""

    metadata = METADATA

    def __init__(self, env_id: str = "JaxGrid-All-v0", render_mode: str | None = None, **overrides):
        if render_mode is not None and render_mode not in METADATA["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {METADATA['render_modes']}, got {render_mode!r}")
        self.functional_env, self.params = make(env_id, **overrides)
        self.render_mode = render_mode
        self.observation_space = gymnasium_space(self.functional_env.observation_space(self.params))
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self._key: jax.Array | None = None
        self._state: EnvState | None = None

    @property
    def state(self) -> EnvState | None:
        return self._state

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = _seed_key(seed, self.np_random)
        self._key, self._state, columns = _reset_one(self._key, self.params)
        return _obs_from_columns(np.asarray(columns)), {}

    def step(self, action):
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        check_action(action)
        self._state, columns = _step_one(self._state, int(action), self.params)
        obs, reward, terminated, truncated, extra = _step_from_columns(np.asarray(columns))
        return obs, float(reward), bool(terminated), bool(truncated), {k: bool(v) for k, v in extra.items()}

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return render(jax.device_get(self._state), self.params)


# The jitted calls: each returns the next key (split inside: a split outside would be one more dispatch),
# the device state, and the host's columns.


@partial(jax.jit, static_argnames="params")
def _reset_one(key, params):
    key, sub = jax.random.split(key)
    obs, state = reset_obs_first(sub, params)
    return key, state, _obs_columns(obs)


@partial(jax.jit, static_argnames="params")
def _step_one(state, action, params):
    obs, state, reward, _, info = step_transition(None, state, action, params)
    return state, _step_columns(obs, reward, info)


@partial(jax.jit, static_argnames="params")
def _step_batch(key, state, actions, params):
    """The step's columns, then the final obs' (the finished episodes' last obs; elsewhere the same obs)."""
    key, sub = jax.random.split(key)
    keys = jax.random.split(sub, actions.shape[0])
    obs, state, reward, _, info = jax.vmap(step_auto_reset, in_axes=(0, 0, 0, None))(keys, state, actions, params)
    return key, state, jnp.concatenate([_step_columns(obs, reward, info), _obs_columns(info["final_obs"])], axis=-1)


class GymnasiumVectorEnv(gym.vector.VectorEnv):
    """`num_envs` jaxgrid envs stepped by one jitted, vmapped call of the gymnax-style step.

    Same-step auto-reset: where an episode ends, the returned obs is the next episode's first, the last one
    is `infos["final_obs"][i]` (None elsewhere, `infos["_final_obs"]` the mask) and its info is in
    `infos["final_info"]`, as Gymnasium's SyncVectorEnv lays them out. The per-step info keys
    (`subtask_success`, `done_action`, `reached_goal`) come with all-True masks."""

    metadata = dict(METADATA, autoreset_mode=AutoresetMode.SAME_STEP)

    def __init__(self, env_id: str = "JaxGrid-All-v0", num_envs: int = 1, render_mode: str | None = None,
                 **overrides):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None and render_mode not in METADATA["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {METADATA['render_modes']}, got {render_mode!r}")
        self.functional_env, self.params = make(env_id, **overrides)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_observation_space = gymnasium_space(self.functional_env.observation_space(self.params))
        self.single_action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._key: jax.Array | None = None
        self._state: EnvState | None = None

    @property
    def state(self) -> EnvState | None:
        """The batched `EnvState` (leading axis num_envs)."""
        return self._state

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = _seed_key(seed, self.np_random)
        # the single env's compiled reset, once per env: a vmapped one would be another compile of the
        # layout generator (seconds) for each num_envs, and a vector env resets all its envs only here
        states, columns = [], []
        for _ in range(self.num_envs):
            self._key, state, row = _reset_one(self._key, self.params)
            states.append(state)
            columns.append(row)
        self._state = jax.tree.map(lambda *leaves: jnp.stack(leaves), *states)
        return _obs_from_columns(np.stack(jax.device_get(columns))), {}

    def step(self, actions):
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        actions = self._checked(actions)
        self._key, self._state, columns = _step_batch(self._key, self._state, actions, self.params)
        columns = np.asarray(columns)
        obs, reward, terminated, truncated, extra = _step_from_columns(columns[:, :-OBS_COLUMNS])
        everywhere = np.ones(self.num_envs, bool)
        infos: dict[str, Any] = {}
        for k, v in extra.items():
            infos[k], infos[f"_{k}"] = np.asarray(v), everywhere.copy()
        ended = np.asarray(terminated | truncated)
        if ended.any():
            final = _obs_from_columns(columns[:, -OBS_COLUMNS:])
            per_env = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                per_env[i] = {name: value[i].copy() for name, value in final.items()}
            infos["final_obs"], infos["_final_obs"] = per_env, ended
            infos["final_info"] = {}
            for k, v in extra.items():
                infos["final_info"][k], infos["final_info"][f"_{k}"] = np.asarray(v).copy(), ended.copy()
            infos["_final_info"] = ended.copy()
        return obs, reward, terminated, truncated, infos

    def _checked(self, actions) -> np.ndarray:
        """(num_envs,) int32 actions, or a TypeError / ValueError saying what is wrong."""
        values = np.asarray(actions)
        if values.dtype == np.bool_ or not np.issubdtype(values.dtype, np.integer):
            raise TypeError(f"actions are integers in 0..{NUM_ACTIONS - 1}, got dtype {values.dtype}")
        if values.shape != (self.num_envs,):
            raise ValueError(f"expected one action per env, shape ({self.num_envs},), got shape {values.shape}")
        bad = np.flatnonzero((values < 0) | (values >= NUM_ACTIONS))
        if bad.size:
            raise ValueError(f"actions out of range 0..{NUM_ACTIONS - 1} at envs {bad.tolist()}: "
                             f"{values[bad].tolist()}")
        return values.astype(np.int32)

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        state = jax.device_get(self._state)
        return tuple(render(state, self.params, index=i) for i in range(self.num_envs))


def register_all() -> None:
    """Register every jaxgrid id with Gymnasium (single and vector entry points); run on import."""
    for env_id in registered_environments():
        gym.register(id=env_id, entry_point=f"{__name__}:GymnasiumEnv", vector_entry_point=f"{__name__}:GymnasiumVectorEnv",
                     kwargs={"env_id": env_id}, disable_env_checker=False)


register_all()
