"""Distillation: the KL loss, dataset collection (shapes, dtypes, labels from the right
teacher, the successful-episodes filter), learning a teacher's actions from a tiny dataset,
DAgger labels, the CLI end to end and its one-line error for a missing teacher.

The teachers are four fixed, randomly initialised networks of a tiny architecture (so the
tests compile and run fast), their action heads scaled up so that each has a peaked,
state-dependent policy: distinct teachers whose labels can be told apart, and a mapping a
learner can be seen to learn. One session fixture saves them as checkpoints and collects
one small dataset that several tests share.
"""

from __future__ import annotations

import csv
import functools
import json
import os
import shutil
import signal

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_nets import TINY_NET

from jaxgrid.missions import KIND_NAMES
from train import checkpoint as ckpt
from train import distill as D
from train.executors import load_model
from train.network import ActorCritic, NetworkConfig, init_params

CFG = D.DistillConfig(episodes=8, num_envs=8, epochs=2, batch_size=64, heldout=0.1, seed=3)
HEAD_SCALE = 8.0  # logits x 8: a peaked policy (a random head alone is close to uniform)


def peaked_random_params(seed: int):
    _, params = init_params(jax.random.key(seed), TINY_NET)
    head = sorted(params["actor"])[-1]
    params["actor"][head]["kernel"] = params["actor"][head]["kernel"] * HEAD_SCALE
    return params


@pytest.fixture(scope="session")
def teacher_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("teachers")
    paths = {}
    for i, name in enumerate(D.DEFAULT_TEACHERS):
        config = dict(network=TINY_NET.to_dict(), ppo=dict(task=name))
        ckpt.save(root / name / ckpt.CKPT_DIR, 0, peaked_random_params(100 + i), config, dict(update=0))
        paths[name] = str(root / name)
    return paths


@pytest.fixture(scope="session")
def teachers(teacher_dirs):
    return D.load_teachers(teacher_dirs)


@pytest.fixture(scope="session")
def dataset(teachers):
    return D.collect(CFG, teachers, jax.random.key(0), CFG.episodes)


@functools.lru_cache(maxsize=None)
def _probs_fn(network: NetworkConfig):
    model = ActorCritic(network)
    return jax.jit(lambda params, obs: model.apply({"params": params}, obs)[0].probs)


def policy_probs(network: NetworkConfig, params, obs, chunk: int = 256) -> np.ndarray:
    """A network's softmax on host-side samples, computed independently of the collector
    (jitted, in fixed-size padded chunks: one compile for every call)."""
    n = obs.mission_id.shape[0]
    rows = np.resize(np.arange(n), -(-n // chunk) * chunk)
    fn = _probs_fn(network)
    out = [np.asarray(fn(params, jax.tree.map(lambda x: x[rows[i : i + chunk]], obs))) for i in range(0, rows.size, chunk)]
    return np.concatenate(out)[:n]


def teacher_probs(teachers: D.Teachers, kind: int, obs) -> np.ndarray:
    return policy_probs(teachers.network, jax.tree.map(lambda x: x[kind], teachers.params), obs)


def assert_labels_from_kind_teacher(teachers, data: D.Dataset, per_kind: int = 64):
    kinds = data.kind
    for k in range(len(KIND_NAMES)):
        rows = np.flatnonzero(kinds == k)[:per_kind]
        assert rows.size, f"no samples of kind {KIND_NAMES[k]}"
        sub = D.take(data, rows)
        np.testing.assert_allclose(sub.probs, teacher_probs(teachers, k, sub.obs), atol=1e-5)
        for other in set(range(len(KIND_NAMES))) - {k}:  # the teachers are distinguishable
            assert np.abs(sub.probs - teacher_probs(teachers, other, sub.obs)).max() > 1e-2


# --- the loss ------------------------------------------------------------------------


def test_kl_is_zero_for_equal_distributions_and_positive_otherwise():
    logits = jax.random.normal(jax.random.key(0), (32, 7)) * 3
    p = jax.nn.softmax(logits)
    np.testing.assert_allclose(D.kl_divergence(p, logits), 0.0, atol=1e-6)
    np.testing.assert_allclose(D.kl_divergence(p, logits + 5.0), 0.0, atol=1e-6)  # logits are shift-invariant
    other = jax.random.normal(jax.random.key(1), (32, 7))
    kl = np.asarray(D.kl_divergence(p, other))
    assert kl.shape == (32,) and np.all(kl > 1e-3)
    q = np.asarray(jax.nn.softmax(other), np.float64)
    p64 = np.asarray(p, np.float64)
    np.testing.assert_allclose(kl, (p64 * (np.log(p64) - np.log(q))).sum(-1), rtol=1e-4)
    # a one-hot teacher: 0 log 0 = 0, the loss is the cross-entropy
    one_hot = jax.nn.one_hot(jnp.arange(32) % 7, 7)
    np.testing.assert_allclose(D.kl_divergence(one_hot, other), -np.log(q[np.arange(32), np.arange(32) % 7]), rtol=1e-4)


def test_sharpened_teacher_keeps_its_argmax_and_loses_entropy():
    p = jax.nn.softmax(jax.random.normal(jax.random.key(0), (64, 7)) * 2)
    assert D.sharpen(p, 1.0) is p
    sharp = D.sharpen(p, 0.5)
    np.testing.assert_allclose(sharp.sum(-1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(sharp.argmax(-1), p.argmax(-1))
    np.testing.assert_allclose(sharp, p**2 / (p**2).sum(-1, keepdims=True), rtol=1e-4)  # T = 1/2: p^2, renormalised
    entropy = lambda q: -(q * np.log(q)).sum(-1)  # noqa: E731
    assert np.all(entropy(np.asarray(sharp)) < entropy(np.asarray(p)))
    np.testing.assert_allclose(D.sharpen(jax.nn.one_hot(jnp.arange(4), 7), 0.3), jax.nn.one_hot(jnp.arange(4), 7), atol=1e-6)


@pytest.mark.slow
def test_kind_weights_and_temperature_reach_the_learners_loss(teachers, dataset):
    """The learner's held-out KL is the kind-weighted mean of the per-sample KL to the sharpened teacher."""
    data, _ = dataset
    params = peaked_random_params(11)
    rows, weight = D.eval_batches(np.arange(len(data)), 64)
    q_logits = jnp.log(jnp.asarray(policy_probs(TINY_NET, params, data.obs)))
    weights, temperature = (3.0, 1.0, 0.5, 2.0), 0.5
    per_sample = np.asarray(D.kl_divergence(D.sharpen(jnp.asarray(data.probs), temperature), q_logits))
    w = np.asarray(weights)[data.kind]
    learner = D.make_learner(TINY_NET, 64, 1e-8, weights, temperature)
    kl, agree = map(float, learner.evaluate(params, data, rows, weight))
    np.testing.assert_allclose(kl, (w * per_sample).sum() / w.sum(), rtol=1e-4)
    plain, plain_agree = map(float, D.make_learner(TINY_NET, 64).evaluate(params, data, rows, weight))
    np.testing.assert_allclose(plain, np.asarray(D.kl_divergence(jnp.asarray(data.probs), q_logits)).mean(), rtol=1e-4)
    assert plain_agree == agree  # the argmax agreement is neither weighted nor sharpened
    with pytest.raises(ValueError, match="kind_weights"):
        CFG.replace(kind_weights=(1.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="teacher_temperature"):
        CFG.replace(teacher_temperature=0.0)
    assert D.parse_kind_weights(["goto_goal=2", "toggle=1.5"]) == (1.0, 1.5, 1.0, 2.0)  # KIND_NAMES order
    for bad in (["goal=2"], ["toggle"], ["toggle=x"]):
        with pytest.raises(ValueError, match="--kind-weights"):
            D.parse_kind_weights(bad)


# --- dataset collection --------------------------------------------------------------


@pytest.mark.slow
def test_dataset_shapes_dtypes_and_stats(dataset):
    data, stats = dataset
    s = len(data)
    chex.assert_shape(data.obs.image, (s, 4, 7, 7, 3))
    chex.assert_type(data.obs.image, np.uint8)
    chex.assert_shape(data.obs.direction, (s, 4, 4))
    chex.assert_type(data.obs.direction, np.uint8)
    chex.assert_shape(data.obs.mission, (s, 32))
    chex.assert_type(data.obs.mission, np.uint8)
    chex.assert_shape(data.obs.mission_id, (s,))
    chex.assert_type(data.obs.mission_id, np.int32)
    chex.assert_shape(data.probs, (s, 7))
    chex.assert_type(data.probs, np.float32)
    chex.assert_shape(data.episode, (s,))
    np.testing.assert_allclose(data.probs.sum(-1), 1.0, atol=1e-5)
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(data))  # host memory
    kinds = data.kind
    for k, kind in enumerate(KIND_NAMES):
        assert stats[kind]["episodes"] == CFG.episodes
        assert stats[kind]["samples"] == int((kinds == k).sum())
    assert stats["env_steps"] == s  # every episode kept (no filter by default)
    # episodes are contiguous, in time order: each starts from a zero-filled frame stack
    ep = data.episode
    assert np.unique(ep).size == len(KIND_NAMES) * CFG.episodes
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    assert starts.size == np.unique(ep).size
    assert not data.obs.direction[starts, :3].any() and np.all(data.obs.direction[starts, 3].sum(-1) == 1)
    assert not data.obs.image[starts, :3].any()
    # the mission of an episode is fixed, and the tokens are the mission table's
    from jaxgrid.missions import MISSION_TOKENS

    np.testing.assert_array_equal(data.obs.mission, MISSION_TOKENS[data.obs.mission_id])
    assert all(np.unique(data.obs.mission_id[ep == e]).size == 1 for e in np.unique(ep)[:16])


@pytest.mark.slow
def test_labels_come_from_the_teacher_of_the_episodes_subtask(teachers, dataset):
    assert_labels_from_kind_teacher(teachers, dataset[0])


@pytest.mark.slow
def test_teacher_acts_greedily(teachers, dataset):
    """Consecutive samples of an episode: the direction changes exactly as the teacher's argmax says for turns."""
    data, _ = dataset
    ep, actions = data.episode, data.probs.argmax(-1)
    same = ep[1:] == ep[:-1]
    before, after = data.obs.direction[:-1, 3].argmax(-1), data.obs.direction[1:, 3].argmax(-1)
    turn = {0: -1, 1: 1}
    for i in np.flatnonzero(same):
        expected = (before[i] + turn.get(int(actions[i]), 0)) % 4
        assert after[i] == expected, (i, actions[i], before[i], after[i])


@pytest.mark.slow
def test_successful_only_keeps_the_successful_episodes(teachers):
    data, stats = D.collect(CFG, teachers, jax.random.key(0), CFG.episodes, successful_only=True)
    n_success = sum(round(stats[k]["success"] * stats[k]["episodes"]) for k in KIND_NAMES)
    assert np.unique(data.episode).size == n_success
    assert stats["env_steps"] >= len(data)


@pytest.mark.slow
def test_kind_episode_factors_collect_that_many_episodes_of_each_kind(teachers, dataset):
    """Per-kind factors change how many episodes of each kind are played and kept, and only that:
    a kind's episodes are the first n of the layouts a plain run draws."""
    factors = (2.0, 0.5, 1.0, 1.5)  # KIND_NAMES order
    cfg = CFG.replace(kind_episode_factors=factors)
    assert cfg.kind_episodes(CFG.episodes) == (16, 4, 8, 12)
    data, stats = D.collect(cfg, teachers, jax.random.key(0), CFG.episodes)
    kinds = data.kind
    for k, kind in enumerate(KIND_NAMES):
        n = cfg.kind_episodes(CFG.episodes)[k]
        assert stats[kind]["episodes"] == n
        assert np.unique(data.episode[kinds == k]).size == n
        assert stats[kind]["samples"] == int((kinds == k).sum())
    assert stats["env_steps"] == len(data)
    # the first chunk holds the same layouts as the plain run: a kind's first episodes are identical
    plain, _ = dataset
    k = KIND_NAMES.index("toggle")  # factor 0.5: its 4 episodes are the plain run's first 4
    ep_plain = np.unique(plain.episode[plain.kind == k])[:4]
    ep_new = np.unique(data.episode[kinds == k])
    np.testing.assert_array_equal(
        plain.obs.image[np.isin(plain.episode, ep_plain)], data.obs.image[np.isin(data.episode, ep_new)]
    )
    with pytest.raises(ValueError, match="kind_episode_factors"):
        CFG.replace(kind_episode_factors=(1.0, 1.0, 0.0, 1.0))
    assert D.parse_kind_weights(["pickup=3"], "--kind-episode-factors") == (1.0, 1.0, 3.0, 1.0)
    with pytest.raises(ValueError, match="--kind-episode-factors"):
        D.parse_kind_weights(["pick=3"], "--kind-episode-factors")


# --- learning ------------------------------------------------------------------------


def kl_and_agreement(params, data: D.Dataset) -> tuple[float, float]:
    q = policy_probs(TINY_NET, params, data.obs).astype(np.float64)
    p = data.probs.astype(np.float64)
    kl = (p * (np.log(np.maximum(p, 1e-30)) - np.log(np.maximum(q, 1e-30)))).sum(-1).mean()
    return float(kl), float((q.argmax(-1) == p.argmax(-1)).mean())


@pytest.mark.slow
def test_distillation_raises_agreement_well_above_chance(tmp_path, teachers, dataset):
    data, _ = dataset
    cfg = CFG.replace(epochs=6, lr=1e-2, heldout=0.0)
    run = D.Run(tmp_path / "run", cfg, teachers.network, {}, log=lambda _: None)
    rows = np.arange(len(data), dtype=np.int32)
    learner0 = init_params(jax.random.key(7), TINY_NET)[1]
    loss0, agree0 = kl_and_agreement(learner0, data)
    result = D.fit(run, learner0, data, rows, rows[:0], cfg.epochs, 0, jax.random.key(1))
    loss1, agree1 = kl_and_agreement(result["params"], data)
    labels = data.probs.argmax(-1)
    majority = np.bincount(labels, minlength=7).max() / labels.size  # the best constant policy
    assert loss1 < 0.5 * loss0, (loss0, loss1)
    assert agree1 > max(agree0, majority) + 0.15 and agree1 > 0.6, (agree0, agree1, majority)
    # the kept checkpoint is the best by loss (no held-out split: the training loss) and loads for evaluation
    _, params, restored = load_model(tmp_path / "run")
    assert restored.meta["epoch"] == result["best_epoch"]
    assert ckpt.trained_task(restored.config) == "all" and NetworkConfig.from_dict(restored.config["network"]) == TINY_NET
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(result["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    print(f"KL {loss0:.3f} -> {loss1:.3f}, agreement {agree0:.3f} -> {agree1:.3f} (majority {majority:.3f})")


@pytest.mark.slow
def test_dagger_labels_learner_states_with_the_right_teacher(teachers):
    learner = peaked_random_params(999)
    data, stats = D.collect(CFG, teachers, jax.random.key(5), CFG.episodes, learner_params=learner)
    assert all(stats[k]["episodes"] == CFG.episodes for k in KIND_NAMES)
    assert_labels_from_kind_teacher(teachers, data)
    # the learner acted: its own greedy turns, not the teacher's, explain the trajectory
    actions = policy_probs(TINY_NET, learner, data.obs).argmax(-1)
    ep = data.episode
    same = np.flatnonzero(ep[1:] == ep[:-1])
    before, after = data.obs.direction[:-1, 3].argmax(-1), data.obs.direction[1:, 3].argmax(-1)
    turn = {0: -1, 1: 1}
    expected = (before[same] + np.array([turn.get(int(a), 0) for a in actions[same]])) % 4
    np.testing.assert_array_equal(after[same], expected)


# --- the CLI -------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_end_to_end_with_dagger(tmp_path, teacher_dirs):
    out = tmp_path / "run"
    args = ["--teachers"] + [f"{k}={v}" for k, v in teacher_dirs.items()]
    args += ["--episodes", "8", "--num-envs", "8", "--epochs", "2", "--batch-size", "64", "--seed", "3"]
    args += ["--dagger", "--rounds", "1", "--dagger-episodes", "8", "--out", str(out), "--json", str(tmp_path / "s.json")]
    assert D.main(args) == 0
    with open(out / "curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["round"]), int(r["epoch"])) for r in rows] == [(0, 1), (0, 2), (1, 1), (1, 2)]
    assert all(np.isfinite(float(r["heldout_loss"])) for r in rows)
    assert (out / "curve.png").stat().st_size > 1000
    summary = json.loads((tmp_path / "s.json").read_text())
    assert [r["round"] for r in summary["rounds"]] == [0, 1]
    assert summary["rounds"][1]["samples"] > summary["teacher_dataset"]["samples"]
    assert set(summary["rounds"][1]["learner_rollouts"]) >= set(KIND_NAMES)
    _, _, best = load_model(out)  # what `train/evaluate.py OUT` reads: the best of the last round
    assert best.meta["round"] == 1 and ckpt.trained_task(best.config) == "all"
    last = ckpt.load(out / "last")
    assert last.meta["round"] == 1 and last.meta["epoch"] == 2
    assert D.main(args) == 2  # the run directory is not overwritten


def test_missing_teacher_is_a_one_line_error(tmp_path, teacher_dirs, capsys):
    missing = tmp_path / "no_such_ckpt"
    args = ["--teachers", f"pickup={missing}"] + [f"{k}={v}" for k, v in teacher_dirs.items() if k != "pickup"]
    assert D.main(args + ["--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(missing) in err and "teacher pickup" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()
    assert D.main(["--teachers", "jump=x", "--out", str(tmp_path / "run")]) == 2
    assert "unknown teacher 'jump'" in capsys.readouterr().err


# --- stop and --resume -----------------------------------------------------------------

RESUME_CFG = CFG.replace(epochs=3, dagger_rounds=1, dagger_episodes=8)
TIMED = {"wall_s", "samples_per_s"}  # the host's timings differ between runs


def distill_rows(run):
    with open(run / "curve.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIMED} for r in csv.DictReader(f)]


def stopped_run(out, teacher_dirs, after: str):
    """A run sent SIGTERM as it logs `after` (an epoch line): it stops after that epoch with exit code 143."""
    def log(line):
        if line.startswith(f"[distill] {after} "):
            os.kill(os.getpid(), signal.SIGTERM)
    summary = D.distill(RESUME_CFG, teacher_dirs, out, log=log, ckpt_minutes=0.0)
    assert summary["exit_code"] == 143 and summary["stopped"] == "SIGTERM"


@pytest.fixture(scope="module")
def straight_distill(tmp_path_factory, teacher_dirs):
    out = tmp_path_factory.mktemp("distill") / "straight"
    assert D.distill(RESUME_CFG, teacher_dirs, out, log=lambda _: None, ckpt_minutes=0.0)["exit_code"] == 0
    return out


@pytest.mark.slow
@pytest.mark.parametrize("after", ["round 0 epoch 2/3", "round 0 epoch 3/3", "round 1 epoch 1/3", "killed"])
def test_a_stopped_run_resumes_to_the_straight_runs_end(after, straight_distill, teacher_dirs, tmp_path, capsys):
    """Stopped inside round 0, at its end (before the DAgger round collects) and inside the DAgger round; "killed":
    stopped at round 1 epoch 2 with last/ put back to round 1 epoch 1, as a kill -9 between two last/ saves leaves
    it (the best, the CSV rows and the round already a step ahead). --resume ends on the straight run's last and
    best parameters and CSV rows, bit for bit."""
    out = tmp_path / "run"
    if after == "killed":
        stopped_run(tmp_path / "earlier", teacher_dirs, "round 1 epoch 1/3")
        stopped_run(out, teacher_dirs, "round 1 epoch 2/3")
        shutil.rmtree(out / "last")
        shutil.copytree(tmp_path / "earlier" / "last", out / "last")
    else:
        stopped_run(out, teacher_dirs, after)
    assert D.main(["--out", str(out), "--resume"]) == 0
    assert "resuming" in capsys.readouterr().out
    for item in ("last", ""):  # last/: the final parameters; the run itself: the best (what evaluate reads)
        a, b = ckpt.load(straight_distill / item), ckpt.load(out / item)
        assert a.meta["samples_seen"] == b.meta["samples_seen"]
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert distill_rows(out) == distill_rows(straight_distill)
    assert [r["round"] for r in json.loads((out / "summary.json").read_text())["rounds"]] == [0, 1]


def test_resume_refuses_changed_flags_and_a_folder_without_last(tmp_path, teacher_dirs, capsys):
    assert D.main(["--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    run = tmp_path / "run"
    config = dict(network=TINY_NET.to_dict(), task="all", distill=dict(RESUME_CFG.to_dict(), teachers=list(teacher_dirs.values())))
    ckpt.save(run / "last", 64, init_params(jax.random.key(0), TINY_NET)[1], config, dict(round=0, epoch=1))
    assert D.main(["--out", str(run), "--resume", "--epochs", "9", "--init-from", "x"]) == 2
    err = capsys.readouterr().err
    assert "would change it: --epochs 9, --init-from" in err and len(err.strip().splitlines()) == 1
    assert D.main(["--resume"]) == 2
    assert "--resume needs --out" in capsys.readouterr().err
