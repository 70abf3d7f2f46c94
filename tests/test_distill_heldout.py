"""Distillation's held-out data: the split keeps whole episodes on one side and holds out the
configured fraction of them, the learning-rate schedule is the documented one, and keep-best
picks the epoch with the lowest held-out KL, not the last one.

The datasets here are synthetic (random observations, labels chosen by the test), so no teacher
is loaded and no episode is played: the split only reads episode ids, and keep-best only needs a
held-out loss whose minimum the test can place. tests/test_distill.py covers collection, labels
and the CLI with real (tiny) teachers.
"""

from __future__ import annotations

import csv

import jax
import numpy as np
import pytest
from tiny_nets import TINY_NET

from jaxgrid import wrappers as W
from jaxgrid.missions import MISSION_TOKENS, NUM_MISSIONS
from train import distill as D
from train.executors import load_model
from train.network import init_params


def synthetic_dataset(lengths, probs: np.ndarray | None = None, seed: int = 0, shuffle: bool = False) -> D.Dataset:
    """Episodes of the given lengths (episode i has lengths[i] samples), random valid observations,
    `probs` (7,) as every sample's label (uniform by default). `shuffle` interleaves the episodes'
    rows, so a split that cut the rows by position would show up as a leak."""
    rng = np.random.default_rng(seed)
    episode = np.repeat(np.arange(len(lengths), dtype=np.int32), lengths)
    if shuffle:
        episode = rng.permutation(episode)
    s = episode.size
    mission_id = rng.integers(0, NUM_MISSIONS, len(lengths)).astype(np.int32)[episode]  # one mission per episode
    obs = W.StackedObservation(
        image=rng.integers(0, 11, (s, 4, 7, 7, 3), dtype=np.uint8),
        direction=np.eye(4, dtype=np.uint8)[rng.integers(0, 4, (s, 4))],
        mission=np.asarray(MISSION_TOKENS, np.uint8)[mission_id],
        mission_id=mission_id,
    )
    probs = np.full(7, 1 / 7, np.float32) if probs is None else np.asarray(probs, np.float32)
    return D.Dataset(obs=obs, probs=np.broadcast_to(probs, (s, 7)).copy(), episode=episode)


# --- the held-out split --------------------------------------------------------------


@pytest.mark.parametrize("shuffle", [False, True], ids=["contiguous", "interleaved"])
@pytest.mark.parametrize("fraction,n_held", [(0.05, 10), (0.1, 20), (0.3, 60), (0.001, 1)])
def test_split_holds_out_whole_episodes_in_the_configured_fraction(fraction, n_held, shuffle):
    lengths = np.random.default_rng(1).integers(1, 40, 200)  # 200 episodes of 1..39 steps
    data = synthetic_dataset(lengths, shuffle=shuffle)
    train, held = D.split_heldout(data, fraction, jax.random.key(7))
    assert train.dtype == held.dtype == np.int32
    # every sample is on exactly one side
    np.testing.assert_array_equal(np.sort(np.concatenate([train, held])), np.arange(len(data)))
    train_eps, held_eps = np.unique(data.episode[train]), np.unique(data.episode[held])
    assert not np.intersect1d(train_eps, held_eps).size, "an episode has samples on both sides"
    # the fraction is of episodes (not of samples); at least one is held out
    assert held_eps.size == n_held and train_eps.size == 200 - n_held
    # whole episodes: a held-out episode's samples are all held out
    np.testing.assert_array_equal(np.sort(held), np.flatnonzero(np.isin(data.episode, held_eps)))


def test_split_is_random_by_key_and_reproducible():
    data = synthetic_dataset(np.full(100, 5))
    held_episodes = lambda seed: tuple(np.unique(data.episode[D.split_heldout(data, 0.1, jax.random.key(seed))[1]]))  # noqa: E731
    held = {seed: held_episodes(seed) for seed in (0, 1, 2)}
    assert len(set(held.values())) == 3  # the key picks the episodes
    assert held[0] != tuple(range(10))  # not simply the first ones
    assert held_episodes(0) == held[0]


def test_split_holds_nothing_out_at_zero_or_with_one_episode():
    many, one = synthetic_dataset(np.full(20, 3)), synthetic_dataset([12])
    for data, fraction in ((many, 0.0), (one, 0.5)):
        train, held = D.split_heldout(data, fraction, jax.random.key(0))
        assert held.size == 0
        np.testing.assert_array_equal(train, np.arange(len(data)))
    _, held = D.split_heldout(synthetic_dataset([4, 4]), 0.05, jax.random.key(0))
    assert held.size == 4  # two episodes, a small fraction: still one held out


# --- the learning-rate schedule ------------------------------------------------------


def test_epoch_lr_is_lr_times_decay_per_finished_epoch():
    """`lr` at epoch 1, then x `lr_decay` per epoch (PyTorch's ExponentialLR stepped once per epoch)."""
    halving = D.DistillConfig(lr=1.0, lr_decay=0.5)  # powers of two: exact in binary floating point
    assert [D.epoch_lr(halving, e) for e in (1, 2, 3, 11)] == [1.0, 0.5, 0.25, 2.0**-10]
    cfg = D.DistillConfig()  # SPEC Part B 5.3: 3e-3, x 0.99 per epoch, 500 epochs
    assert D.epoch_lr(cfg, 1) == 3e-3
    assert D.epoch_lr(cfg, 2) == pytest.approx(2.97e-3, rel=1e-12)
    assert D.epoch_lr(cfg, 101) == pytest.approx(3e-3 * 0.366032341273229, rel=1e-12)  # 0.99**100
    assert D.epoch_lr(cfg, cfg.epochs) == pytest.approx(1.99106e-5, rel=1e-5)  # 3e-3 x 0.99**499
    assert D.epoch_lr(D.DistillConfig(lr_decay=1.0), 500) == 3e-3  # no decay: constant


# --- keep-best on held-out data ------------------------------------------------------

# Training episodes are labelled with a peaked distribution, held-out ones with a milder one on
# the same action: as the learner moves from its (near-uniform) initial policy towards the
# training labels, its held-out KL first falls and then rises again, so the best held-out epoch
# is strictly before the last while the training loss falls throughout.
TRAIN_PROBS = np.r_[0.94, np.full(6, 0.01)]
HELD_PROBS = np.r_[0.4, np.full(6, 0.1)]
FIT_CFG = D.DistillConfig(episodes=8, num_envs=8, epochs=8, batch_size=64, lr=5e-4, heldout=0.25, seed=3)


@pytest.mark.slow  # compiles the learner (10-20 s of XLA on 2 cores)
def test_keep_best_saves_the_epoch_with_the_lowest_heldout_loss(tmp_path, monkeypatch):
    monkeypatch.setattr(D, "plot_curve", lambda *_: None)  # the plot (matplotlib, seconds) is not under test
    data = synthetic_dataset(np.full(48, 24), TRAIN_PROBS, seed=5)
    train_rows, held_rows = D.split_heldout(data, FIT_CFG.heldout, jax.random.key(FIT_CFG.seed))
    assert held_rows.size == 12 * 24
    data = data.replace(probs=np.where(np.isin(np.arange(len(data)), held_rows)[:, None], HELD_PROBS, data.probs)
                        .astype(np.float32))  # fmt: skip
    run = D.Run(tmp_path / "run", FIT_CFG, TINY_NET, {}, log=lambda _: None)
    params0 = init_params(jax.random.key(0), TINY_NET)[1]
    result = D.fit(run, params0, data, train_rows, held_rows, FIT_CFG.epochs, 0, jax.random.key(1))
    run.folder.close()

    with open(run.csv_path) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == list(range(1, FIT_CFG.epochs + 1))
    held = np.array([float(r["heldout_loss"]) for r in rows])
    train = np.array([float(r["train_loss"]) for r in rows])
    best_epoch = int(np.argmin(held)) + 1
    # the scenario holds: the held-out minimum is inside the run, the training loss only falls
    assert 1 < best_epoch < FIT_CFG.epochs, held
    assert np.all(np.diff(train) < 0), train
    # the CSV marks every new held-out minimum, and its learning rates are the schedule's
    running_min = np.minimum.accumulate(held)
    expected_best = np.r_[True, running_min[1:] < running_min[:-1]]
    np.testing.assert_array_equal([int(r["best"]) for r in rows], expected_best.astype(int))
    assert [float(r["lr"]) for r in rows] == [D.epoch_lr(FIT_CFG, e) for e in range(1, FIT_CFG.epochs + 1)]

    assert result["best_epoch"] == best_epoch
    assert result["best_loss"] == pytest.approx(held.min(), rel=1e-6)
    # the checkpoint evaluate.py reads is that epoch's: its parameters are the ones kept, which score that held-out loss
    _, params, restored = load_model(tmp_path / "run")
    assert restored.meta["epoch"] == best_epoch and restored.meta["round"] == 0
    assert restored.meta["heldout_loss"] == pytest.approx(held.min(), rel=1e-6)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(result["params"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    cfg = FIT_CFG  # the learner `fit` made (cached by its arguments): its evaluate is compiled already
    learner = D.make_learner(TINY_NET, cfg.batch_size, cfg.adam_eps, tuple(cfg.kind_weights), cfg.teacher_temperature)
    device_data = jax.device_put(jax.tree.map(lambda x: D.pad_rows(x, D.capacity(len(data))), data))
    kl, _ = learner.evaluate(result["params"], device_data, *D.eval_batches(held_rows, cfg.eval_batch))
    assert float(kl) == pytest.approx(held.min(), rel=1e-5)
    last = D.ckpt.load(tmp_path / "run" / "last")
    assert last.meta["epoch"] == FIT_CFG.epochs and last.meta["heldout_loss"] == pytest.approx(held[-1], rel=1e-6)
