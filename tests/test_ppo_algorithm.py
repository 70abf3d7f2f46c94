"""The PPO pieces against plain NumPy references written from SB3's code: GAE with truncation
bootstrapping, the clipped losses, the learning-rate schedule, the running episode buffer,
and the minibatch shuffle."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train.ppo_algorithm import gae, learning_rate, normalize_advantages, ppo_loss, shuffled_indices
from train.ppo_config import PPOConfig
from train.ppo_update import _push_recent

CFG = PPOConfig()


def gae_reference(reward, value, terminated, truncated, boot_value, last_value, gamma, lam):
    """SB3 RolloutBuffer.compute_returns_and_advantage, with the truncation bootstrap of
    OnPolicyAlgorithm.collect_rollouts (rewards[idx] += gamma * V(terminal_obs))."""
    reward = reward.astype(np.float64).copy()
    t_len, n = reward.shape
    for t in range(t_len):
        for i in range(n):
            if truncated[t, i] and not terminated[t, i]:
                reward[t, i] += gamma * boot_value[i]
    done = terminated | truncated
    adv = np.zeros((t_len, n))
    last = np.zeros(n)
    for t in reversed(range(t_len)):
        next_value = last_value if t == t_len - 1 else value[t + 1]
        nd = 1.0 - done[t]
        delta = reward[t] + gamma * next_value * nd - value[t]
        last = delta + gamma * lam * nd * last
        adv[t] = last
    return adv, adv + value


def test_gae_matches_sb3_with_truncation_bootstrap():
    rng = np.random.default_rng(0)
    t_len, n = 16, 6
    reward = (rng.random((t_len, n)) < 0.1) * rng.random((t_len, n))
    value = rng.normal(size=(t_len, n))
    terminated = rng.random((t_len, n)) < 0.1
    truncated = np.zeros((t_len, n), bool)
    truncated[5, 0] = truncated[9, 2] = truncated[15, 3] = True  # at most one per env
    terminated[9, 2] = True  # truncated and terminated: no bootstrap
    boot_value, last_value = rng.normal(size=n), rng.normal(size=n)
    args = (reward, value, terminated, truncated, boot_value, last_value, CFG.gamma, CFG.gae_lambda)
    adv, ret = gae(*[jnp.asarray(a) if isinstance(a, np.ndarray) else a for a in args])
    want_adv, want_ret = gae_reference(*args)
    np.testing.assert_allclose(adv, want_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, want_ret, rtol=1e-5, atol=1e-5)
    # the bootstrap only touches the truncated-not-terminated steps
    no_boot = gae_reference(reward, value, terminated, truncated, np.zeros(n), last_value, CFG.gamma, CFG.gae_lambda)[0]
    changed = np.abs(want_adv - no_boot).max(axis=0) > 0
    assert changed.tolist() == [True, False, False, True, False, False]


def test_ppo_loss_matches_sb3():
    rng = np.random.default_rng(1)
    b = 64
    log_prob, old_log_prob = rng.normal(size=b) * 0.1 - 1.5, rng.normal(size=b) * 0.1 - 1.5
    value, old_value = rng.normal(size=b), rng.normal(size=b)
    adv, ret, ent = rng.normal(size=b), rng.normal(size=b), rng.random(b) + 1
    normalized = normalize_advantages(jnp.asarray(adv), CFG)
    args = (jnp.asarray(x) for x in (log_prob, ent, value, old_log_prob, old_value, normalized, ret))
    total, terms = ppo_loss(*args, CFG)
    ratio = np.exp(log_prob - old_log_prob)
    a = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-8)
    pg = -np.minimum(a * ratio, a * np.clip(ratio, 1 - CFG.clip_eps, 1 + CFG.clip_eps)).mean()
    v_pred = old_value + np.clip(value - old_value, -CFG.clip_vf, CFG.clip_vf)
    v_loss = np.mean((ret - v_pred) ** 2)
    want = pg + CFG.ent_coef * -ent.mean() + CFG.vf_coef * v_loss
    assert float(terms["pg_loss"]) == pytest.approx(pg, rel=1e-5)
    assert float(terms["v_loss"]) == pytest.approx(v_loss, rel=1e-5)
    assert float(total) == pytest.approx(want, rel=1e-5)
    assert float(terms["clip_frac"]) == pytest.approx(np.mean(np.abs(ratio - 1) > CFG.clip_eps))


def test_advantages_are_normalised_per_minibatch_row():
    """`learn` normalises an epoch's (minibatches, size) advantages at once: each row on its own statistics."""
    scale, shift = np.array([[1.0], [5.0], [0.1]]), np.array([[0.0], [2.0], [-1.0]])
    adv = np.random.default_rng(2).normal(size=(3, 50)) * scale + shift
    got = np.asarray(normalize_advantages(jnp.asarray(adv, jnp.float32), CFG))
    for row, want in zip(got, adv):
        np.testing.assert_allclose(row, (want - want.mean()) / (want.std(ddof=1) + 1e-8), rtol=1e-4, atol=1e-5)
    off = np.asarray(normalize_advantages(jnp.asarray(adv, jnp.float32), CFG.replace(normalize_advantage=False)))
    np.testing.assert_allclose(off, adv, rtol=1e-6)


def test_learning_rate_decays_linearly_from_init_to_final():
    cfg = PPOConfig(total_steps=16384 * 11)
    assert cfg.num_updates == 11
    lrs = [float(learning_rate(cfg, u, cfg.num_updates)) for u in range(11)]
    np.testing.assert_allclose(lrs, np.linspace(cfg.lr_init, cfg.lr_final, 11), rtol=1e-5)


def test_recent_episode_buffer_keeps_the_newest_in_order():
    buf, count = jnp.zeros(5), jnp.int32(0)
    buf, count = _push_recent(buf, count, jnp.array([1.0, 2.0, 3.0]), jnp.array([True, False, True]))
    assert int(count) == 2 and buf.tolist() == [0, 0, 0, 1, 3]
    buf, count = _push_recent(buf, count, jnp.array([4.0, 5.0, 6.0, 7.0]), jnp.array([True, True, True, True]))
    assert int(count) == 5 and buf.tolist() == [3, 4, 5, 6, 7]
    buf, count = _push_recent(buf, count, jnp.array([8.0]), jnp.array([False]))
    assert int(count) == 5 and buf.tolist() == [3, 4, 5, 6, 7]


@pytest.mark.parametrize("n", [1, 7, 16384, 3000])
def test_shuffled_indices_is_a_permutation(n):
    keys = jax.random.split(jax.random.key(0), 3)
    perms = np.asarray(jax.vmap(lambda k: shuffled_indices(k, n))(keys))
    assert perms.dtype == np.int32
    for p in perms:
        np.testing.assert_array_equal(np.sort(p), np.arange(n))
    if n > 7:
        assert not np.array_equal(perms[0], perms[1])
        # no trace of the input order: the rank correlation with the index is near 0
        assert abs(np.corrcoef(perms[0], np.arange(n))[0, 1]) < 0.1


def test_shuffled_indices_is_uniform_over_small_permutations():
    """All 4! orders of 4 items are equally likely (chi-square over 24k draws)."""
    perms = np.asarray(jax.vmap(lambda k: shuffled_indices(k, 4))(jax.random.split(jax.random.key(1), 24_000)))
    codes = perms @ np.array([64, 16, 4, 1])
    counts = np.unique(codes, return_counts=True)[1]
    assert counts.size == 24
    chi2 = ((counts - 1000.0) ** 2 / 1000.0).sum()
    assert chi2 < 49.7  # the 0.999 quantile of chi-square with 23 degrees of freedom
