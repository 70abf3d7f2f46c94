"""The Gymnasium adapter (jaxgrid/gymnasium_env.py): every id registered, every task and room count passing gymnasium's check_env, the
single and vector envs stepping as jaxgrid.step does, and stable-baselines3's PPO training on it."""

import warnings

import jax
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import jaxgrid  # noqa: E402
import jaxgrid.gymnasium_env  # noqa: E402, F401  (registers the ids)
from gymnasium.utils.env_checker import check_env  # noqa: E402

FAST_ID = "JaxGrid-GoToGoal-R1-v0"  # the cheapest world to compile; the tests below share its programs
SHORT = {"max_steps": 10}  # episodes that also truncate (the single and vector env tests share this world's reset)
REF_STEP = jax.jit(jaxgrid.step, static_argnums=3)
REF_VEC_STEP = jax.jit(jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None)), static_argnums=3)


def _obs_equal(got: dict, want, where: str):
    for name in ("image", "direction", "mission", "mission_id"):
        np.testing.assert_array_equal(got[name], np.asarray(getattr(want, name)), err_msg=f"{where}: {name}")


def test_every_id_is_registered_with_both_entry_points():
    for env_id in jaxgrid.registered_environments():
        spec = gym.spec(env_id)
        assert spec.entry_point == "jaxgrid.gymnasium_env:GymnasiumEnv" and spec.kwargs == {"env_id": env_id}
        assert spec.vector_entry_point == "jaxgrid.gymnasium_env:GymnasiumVectorEnv"
    env = gym.make("jaxgrid.gymnasium_env:JaxGrid-Complex-R3-v0", see_through_walls=False)  # module:id form
    assert env.unwrapped.params == jaxgrid.params_for_task("complex", room_counts=(3,), see_through_walls=False)
    with pytest.raises(ValueError, match="did you mean"):
        jaxgrid.gymnasium_env.GymnasiumEnv("JaxGrid-Complx-v0")
    with pytest.raises(ValueError, match="render_mode"):
        jaxgrid.gymnasium_env.GymnasiumEnv(FAST_ID, render_mode="human")


# check_env compiles each id's reset and step (seconds each). It runs on every task's default id and on each room
# count once, on four tasks; the test below it proves that the other R<n> ids differ from a checked one only in
# their room count (their programs are the same code on other static room counts).
CHECKED_FAST = (FAST_ID, "JaxGrid-Complex-v0")
CHECKED = tuple(jaxgrid.registry.id_for(t) for t in jaxgrid.TASKS) + tuple(
    jaxgrid.registry.id_for(t, n) for t, n in zip(("goto_goal", "pickup", "toggle", "complex"), jaxgrid.registry.ROOM_COUNTS)
)


def test_the_unchecked_room_ids_are_their_tasks_world_with_that_room_count():
    assert {jaxgrid.registry.spec(i)[1] for i in CHECKED} == {None, *jaxgrid.registry.ROOM_COUNTS}
    assert {jaxgrid.registry.spec(i)[0] for i in CHECKED} == set(jaxgrid.TASKS)
    for env_id in set(jaxgrid.registered_environments()) - set(CHECKED):
        task, rooms = jaxgrid.registry.spec(env_id)
        default = jaxgrid.registry.params_for_id(jaxgrid.registry.id_for(task))
        assert jaxgrid.registry.params_for_id(env_id) == default.replace(room_counts=(rooms,)), env_id
        gym_env = gym.make(env_id).unwrapped
        assert gym_env.params == jaxgrid.registry.params_for_id(env_id)
        assert gym_env.observation_space == gym.make(jaxgrid.registry.id_for(task)).unwrapped.observation_space


@pytest.mark.parametrize("env_id", [pytest.param(i, marks=() if i in CHECKED_FAST else pytest.mark.slow) for i in CHECKED])
def test_check_env(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's checker warns about what it does not fail on
        env = gym.make(env_id, render_mode="rgb_array")
        check_env(env.unwrapped)
        env.reset(seed=0)
        assert env.render().shape == (11 * 32, 11 * 32, 3)


@pytest.mark.slow
def test_single_env_steps_as_jaxgrid_step():
    env = gym.make(FAST_ID, **SHORT).unwrapped
    obs, info = env.reset(seed=3)
    assert info == {} and obs in env.observation_space
    _obs_equal(obs, jaxgrid.observe(env.state), "reset")
    rng, episodes, truncations = np.random.default_rng(0), 0, 0
    for t in range(60):
        action = int(rng.integers(7))
        before = env.state
        obs, reward, terminated, truncated, info = env.step(action)
        _, ref_obs, ref_reward, ref_terminated, ref_truncated, ref_info = REF_STEP(None, before, action, env.params)
        _obs_equal(obs, ref_obs, f"step {t}")
        assert (reward, terminated, truncated) == (float(ref_reward), bool(ref_terminated), bool(ref_truncated))
        assert info == {k: bool(v) for k, v in ref_info.items()} and type(reward) is float
        if terminated or truncated:
            episodes += 1
            truncations += truncated and not terminated
            env.reset()
    assert episodes > 1 and truncations
    first, _ = env.reset(seed=11)
    env.reset()
    again, _ = env.reset(seed=11)
    _obs_equal(again, jaxgrid.Observation(**first), "reseeded")
    with pytest.raises(ValueError, match="out of range"):
        env.step(7)
    with pytest.raises(TypeError, match="integer"):
        env.step(1.5)


@pytest.mark.slow
def test_vector_env_auto_resets_in_the_same_step():
    n = 4
    envs = gym.make_vec(FAST_ID, num_envs=n, render_mode="rgb_array", **SHORT)
    assert isinstance(envs, jaxgrid.gymnasium_env.GymnasiumVectorEnv) and envs.metadata["autoreset_mode"].value == "SameStep"
    assert envs.single_observation_space == gym.make(FAST_ID).observation_space
    obs, _ = envs.reset(seed=0)
    assert obs in envs.observation_space and obs["image"].shape == (n, 7, 7, 3)
    ends = {"terminated": 0, "truncated": 0}
    envs.action_space.seed(0)
    for t in range(30):
        actions = envs.action_space.sample()
        before = envs.state
        obs, reward, terminated, truncated, infos = envs.step(actions)
        _, ref_obs, ref_reward, ref_terminated, ref_truncated, _ = REF_VEC_STEP(None, before, actions, envs.params)
        assert obs in envs.observation_space and reward.dtype == np.float32 and terminated.dtype == np.bool_
        np.testing.assert_array_equal(reward, ref_reward)
        np.testing.assert_array_equal(terminated, ref_terminated)
        np.testing.assert_array_equal(truncated, ref_truncated)
        ended = terminated | truncated
        ends["terminated"] += int(terminated.sum())
        ends["truncated"] += int((truncated & ~terminated).sum())
        assert infos["_subtask_success"].all() and infos["subtask_success"].shape == (n,)
        for i in range(n):
            want = jax.tree.map(lambda x, i=i: x[i], ref_obs)
            if ended[i]:  # the last obs in infos, a fresh episode in obs
                _obs_equal(infos["final_obs"][i], want, f"step {t}, env {i} (final)")
                assert int(envs.state.step_count[i]) == 0
            else:
                _obs_equal({k: v[i] for k, v in obs.items()}, want, f"step {t}, env {i}")
        if ended.any():
            np.testing.assert_array_equal(infos["_final_obs"], ended)
            assert all(o is None for o in infos["final_obs"][~ended])
        else:
            assert "final_obs" not in infos
    assert ends["terminated"] and ends["truncated"]
    frames = envs.render()
    assert len(frames) == n and frames[0].shape == (352, 352, 3)
    for bad, error in ((np.full(n, 7), ValueError), (np.zeros(n + 1, int), ValueError), (np.zeros(n), TypeError)):
        with pytest.raises(error):
            envs.step(bad)


@pytest.mark.slow
def test_sb3_ppo_trains_on_the_adapter():
    """A few hundred steps of stable-baselines3's PPO (MlpPolicy on the flattened dict obs) through gymnasium.make."""
    sb3 = pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    from gymnasium.wrappers import FlattenObservation
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(FAST_ID, n_envs=2, seed=0, wrapper_class=FlattenObservation)
    model = sb3.PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (2,) and set(action.tolist()) <= set(range(7))
