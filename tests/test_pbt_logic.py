"""PBT's decisions on known scores, no training: which agents exploit replaces and from whom they
copy, how explore moves the copied hyperparameters, what PB2 proposes from a scripted history,
how an agent is scored in the episodes after a copy, and what `--resume` restores (search state,
PRNGs, CSV rows) from a population run killed after a checkpoint.

The host-level tests drive the real `train_population` / `PopulationRun` with the PPO update
replaced by scripted episodes (`ScriptedPopulation`): the scores are known exactly and only the
exploit round compiles (seconds, where one PPO update of a population compiles for a minute).
"""

from __future__ import annotations

import copy
import csv
import io
import shutil
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_nets import TINY_NET

from train import distributed, pbt, pbt_search
from train.pbt import CONTINUOUS, HYPER_FIELDS, SEARCH_SPACE, Choice, Hyperparams, Range
from train.ppo_config import PPOConfig
from train.ppo_update import RECENT, Runner

CATEGORICAL = tuple(name for name in HYPER_FIELDS if isinstance(SEARCH_SPACE[name], Choice))


def _clip_times(x, factor, name):
    """x * factor clipped to the range of `name`, in float32 as perturb computes it."""
    dim = SEARCH_SPACE[name]
    return np.clip(np.float32(x) * np.float32(factor), np.float32(dim.low), np.float32(dim.high))


# --- exploit and explore on hand-made inputs -------------------------------------------------

SCORES = np.array([0.5, 0.1, 0.9, 0.3, 0.7, 0.2, 0.8, 0.4], np.float32)  # worst: 1, 5; best: 2, 6
WORST, BEST = [1, 5], {2, 6}


def _runners(n: int) -> Runner:
    """Agents told apart by their values; the env fields exploit never reads are None."""
    a = jnp.arange(n, dtype=jnp.float32)
    return Runner(params={"w": a[:, None] * jnp.ones((n, 3)), "b": 10 + a}, opt_state=({"mu": -a}, jnp.arange(n)),
                  env=None, pool=None, key=jax.random.split(jax.random.key(0), n), ep_return=a,
                  ep_length=jnp.arange(n), recent_return=jnp.ones((n, RECENT)),
                  recent_length=jnp.ones((n, RECENT), jnp.int32), recent_count=jnp.full(n, RECENT),
                  update=jnp.zeros(n, jnp.int32))  # fmt: skip


@pytest.mark.slow
def test_exploit_replaces_the_worst_with_the_best_and_explore_moves_only_the_copies():
    n = len(SCORES)
    runners, hps = _runners(n), pbt.sample_hparams(jax.random.key(3), n)
    new, new_hps, source, replaced = pbt._exploit_explore(
        jax.random.key(4), runners, hps, jnp.asarray(SCORES), num_replaced=2, resample_p=0.0
    )
    source, replaced = np.asarray(source), np.asarray(replaced)
    assert np.flatnonzero(replaced).tolist() == WORST
    assert set(source[WORST]) <= BEST
    kept = np.flatnonzero(~replaced)
    assert np.array_equal(source[kept], kept)
    for before, after in zip(jax.tree.leaves((runners.params, runners.opt_state)),
                             jax.tree.leaves((new.params, new.opt_state)), strict=True):  # fmt: skip
        assert np.array_equal(np.asarray(after), np.asarray(before)[source])  # every agent holds its source's
    # a copy's recent episodes are its old self's: its score restarts; the envs stay each agent's own
    assert np.array_equal(np.asarray(new.recent_count), np.where(replaced, 0, RECENT))
    assert np.array_equal(np.asarray(new.ep_return), np.asarray(runners.ep_return))
    for name in HYPER_FIELDS:
        old, x = np.asarray(getattr(hps, name)), np.asarray(getattr(new_hps, name))
        assert np.array_equal(x[kept], old[kept]), name
        for a in WORST:
            donor = old[source[a]]
            if name in CATEGORICAL:  # resample_p = 0: only a redraw would change it
                assert x[a] == donor, name
            else:
                assert x[a] in (_clip_times(donor, 0.8, name), _clip_times(donor, 1.25, name)), (name, x[a], donor)


def test_each_replaced_agent_draws_its_donor_uniformly_from_the_top():
    select = jax.jit(pbt.select_donors, static_argnums=2)
    drawn = np.stack([np.asarray(select(jax.random.key(k), jnp.asarray(SCORES), 2)[0]) for k in range(40)])
    for a in WORST:  # each of the worst two copies each of the best two in some rounds
        assert set(drawn[:, a]) == BEST, drawn[:, a]
    # one replaced agent copies the one best
    for k in range(5):
        source, replaced = select(jax.random.key(k), jnp.asarray(SCORES), 1)
        assert np.asarray(replaced).tolist() == [a == 1 for a in range(len(SCORES))]
        assert int(source[1]) == 2


def _hps_at(values: dict, n: int) -> Hyperparams:
    return Hyperparams(**{name: jnp.full(n, values[name], pbt._dtype(name)) for name in HYPER_FIELDS})


@pytest.mark.slow
def test_perturb_multiplies_by_the_factor_and_clips_to_the_range():
    lows = {name: dim.low if isinstance(dim, Range) else dim.values[0] for name, dim in SEARCH_SPACE.items()}
    highs = {name: dim.high if isinstance(dim, Range) else dim.values[-1] for name, dim in SEARCH_SPACE.items()}
    mids = {name: np.asarray(getattr(pbt.initial_hparams(jax.random.key(0), 1, PPOConfig()), name))[0]
            for name in HYPER_FIELDS}  # the defaults: inside every range  # fmt: skip
    mask = jnp.array([True, True, False])
    for factor, start, clipped in ((1.25, highs, highs), (0.8, lows, lows), (1.25, mids, None), (0.8, mids, None)):
        hps = _hps_at(start, 3)
        new = pbt.perturb(jax.random.key(1), hps, mask, resample_p=0.0, factors=(factor,))
        for name in HYPER_FIELDS:
            old, x = np.asarray(getattr(hps, name)), np.asarray(getattr(new, name))
            assert x[2] == old[2], name  # outside the mask
            if name in CATEGORICAL:
                assert np.array_equal(x, old), name
            elif clipped is not None:  # at the bound, moving outwards: stays on the bound
                assert np.all(x[:2] == np.float32(clipped[name])), (name, x)
            else:
                assert np.all(x[:2] == _clip_times(old[0], factor, name)), (name, x)


def test_perturb_redraws_at_the_resample_rate():
    n, p = 4000, 0.25
    hps = pbt.sample_hparams(jax.random.key(5), n)
    # a factor of 1 leaves every value where it is, so what changed was redrawn
    new = pbt.perturb(jax.random.key(6), hps, jnp.ones(n, bool), resample_p=p, factors=(1.0,))
    for name in HYPER_FIELDS:
        changed = np.mean(np.asarray(getattr(new, name)) != np.asarray(getattr(hps, name)))
        dim = SEARCH_SPACE[name]
        expected = p * (1 - 1 / len(dim.values)) if isinstance(dim, Choice) else p  # a redraw may repeat a choice
        assert abs(changed - expected) < 0.03, (name, changed, expected)  # 4.4 standard deviations
    none = pbt.perturb(jax.random.key(6), hps, jnp.zeros(n, bool), resample_p=1.0)
    assert all(np.array_equal(np.asarray(getattr(none, k)), np.asarray(getattr(hps, k))) for k in HYPER_FIELDS)


# --- PB2's proposal from scripted histories ------------------------------------------------


def _history(gain, intervals=4, agents=8, seed=0) -> list[dict]:
    """PB2 records with uniform random hyperparameters; gain(t, hp) scripts the change of score."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(1000, 1000 * (intervals + 1), 1000):
        for _ in range(agents):
            hp = {name: pbt._from_unit(name, rng.uniform()) for name in CONTINUOUS}
            out.append(dict(t=t, hp=hp, gain=float(gain(t, hp))))
    return out


def test_pb2_follows_a_gain_that_changes_over_time():
    pytest.importorskip("sklearn")  # the `pbt` extra
    # a high entropy bonus paid off in the first two intervals and costs in the last two: proposed for the
    # time of the last records (as a round asks), it is low; for the first interval's time, high
    unit = lambda hp: pbt._unit("ent_coef", hp["ent_coef"])  # noqa: E731
    history = _history(lambda t, hp: (unit(hp) - 0.5) * (1 if t <= 2000 else -1))
    late = pbt.pb2_propose(history, 4000, 1, np.random.default_rng(1), kappa=0.0)[0]
    assert unit(late) < 0.2, late
    early = pbt.pb2_propose(history, 1000, 1, np.random.default_rng(1), kappa=0.0)[0]
    assert unit(early) > 0.8, early


def test_pb2_keeps_the_picks_of_one_round_apart():
    pytest.importorskip("sklearn")
    history = _history(lambda t, hp: -((pbt._unit("gamma", hp["gamma"]) - 0.5) ** 2))
    # (test_rounds_on_scripted_scores... repeats a round's proposal from the same rng state)
    two = pbt.pb2_propose(history, 4000, 2, np.random.default_rng(7))
    # each pick joins the data at its predicted mean, which shrinks the bonus there: the next pick differs
    assert two[0] != two[1], two


# --- scoring after a copy ------------------------------------------------------------------


def test_a_score_waits_for_recent_episodes_of_the_agent_itself():
    ret = np.zeros((4, RECENT), np.float32)
    ret[0] = np.tile([0.2, 0.6], RECENT // 2)  # RECENT episodes: its own mean
    ret[1, :] = 0.05  # copied RECENT - 1 episodes ago: the short, successful ones since then (1.0), the rest stale
    ret[1, 1:] = 1.0
    ret[2] = 0.3  # copied, no episode since
    ret[3, :-1], ret[3, -1] = 0.9, 0.0  # the slots are full: only the count says they are old
    count = np.array([RECENT, RECENT - 1, 0, 1])
    start = np.array([0.7, 0.45, 0.25, 0.5])  # 1 and 2: their donors' scores at the copy
    scores = pbt_search.gated_scores(ret, count, start)
    np.testing.assert_allclose(scores, [0.4, 0.45, 0.25, 0.5], rtol=1e-6)


# --- the host loop on scripted episodes: rounds, a kill after a checkpoint, --resume ----------

TINY = PPOConfig(task="goto_goal", room_counts=(1,), num_envs=8, num_steps=8, num_epochs=1, num_minibatches=2,
                 pool_size=32, pool_refresh=16, total_steps=8 * 8 * 8, seed=5, network=TINY_NET)  # fmt: skip
CFG = pbt.PBTConfig(TINY, population=4, interval=2, resample_p=0.0, proposal="pb2")  # rounds at 2, 4, 6 of 8
BATCH = TINY.batch_size
EPISODES = RECENT // 2  # finished per agent and update: a copy scores again two updates later
RETURNS = np.array([  # update u (row u - 1), agent a: the return of each episode a finishes in u
    [0.2, 0.1, 0.8, 0.5],
    [0.2, 0.1, 0.8, 0.5],  # round 2: scores 0.2 0.1 0.8 0.5, agent 1 copies agent 2
    [0.3, 1.0, 0.6, 0.5],  # agent 1's first episodes after its copy look perfect; it keeps agent 2's 0.8
    [0.3, 0.4, 0.6, 0.5],  # round 4: scores 0.3 0.7 0.6 0.5, agent 0 copies agent 1 (PB2 proposes its hps)
    [0.9, 0.4, 0.6, 0.5],  # checkpoint; agent 0 keeps agent 1's 0.7
    [0.9, 0.4, 0.6, 0.2],  # round 6: scores 0.9 0.4 0.6 0.35, agent 3 copies agent 0; then the run is killed
    [0.9, 0.4, 0.6, 0.2],
    [0.9, 0.4, 0.6, 0.2],
])  # fmt: skip
CHECKPOINT_AT = 5  # the last checkpoint before the kill: rows of updates 6-8 were logged after it
CSVS = ("curve.csv", "population.csv")


class ScriptedPopulation(pbt.Population):
    """The population with its PPO update replaced by scripted episodes: in update u each agent a
    finishes EPISODES episodes of return RETURNS[u - 1, a], nothing else moves. Agent a's parameters
    and optimiser state start as the constant a, so copies show in them; no envs are made."""

    def __init__(self, cfg, mesh):
        super().__init__(cfg, mesh)
        self.step = self._scripted_update

    def init_runners(self, key, params=None, opt_state=None, update=0) -> Runner:
        n = self.cfg.population
        ids = np.arange(n)  # NumPy: a jnp op per leaf would compile once per leaf shape

        def agent_ids(like):
            return np.broadcast_to(ids.reshape((n,) + (1,) * (len(like.shape) - 1)), like.shape).astype(like.dtype)

        params_like, opt_like = self.abstract_state()
        runners = Runner(
            params=jax.tree.map(agent_ids, params_like) if params is None else params,
            opt_state=jax.tree.map(agent_ids, opt_like) if opt_state is None else opt_state,
            env=None, pool=None, key=jax.random.split(key, n), ep_return=np.zeros(n, np.float32),
            ep_length=np.zeros(n, np.int32), recent_return=np.zeros((n, RECENT), np.float32),
            recent_length=np.zeros((n, RECENT), np.int32), recent_count=np.zeros(n, np.int32),
            update=np.full(n, update, np.int32),
        )  # fmt: skip
        return distributed.put(runners, self.agent_axis)

    def _scripted_update(self, runners, hps):
        n, u = self.cfg.population, int(runners.update[0]) + 1
        new = jnp.broadcast_to(jnp.asarray(RETURNS[u - 1], jnp.float32)[:, None], (n, EPISODES))
        runners = runners.replace(recent_return=jnp.concatenate([runners.recent_return[:, EPISODES:], new], axis=1),
                                  recent_count=jnp.minimum(runners.recent_count + EPISODES, RECENT),
                                  update=runners.update + 1)  # fmt: skip
        return runners, {"total_loss": jnp.zeros(n)}


def _script(mp: pytest.MonkeyPatch):
    mp.setattr(pbt, "Population", ScriptedPopulation)
    mp.setattr(pbt, "plot_population", lambda *_: None)  # matplotlib: seconds, and tested elsewhere


def _rows(text_lines: list[str]) -> list[dict]:
    return list(csv.DictReader(io.StringIO("\n".join(text_lines))))


def _round(rows: list[dict], update: int) -> list[dict]:
    mine = [r for r in rows if int(r["update"]) == update]
    assert [int(r["agent"]) for r in mine] == list(range(CFG.population)), mine
    return mine


def _hp(row: dict, name: str):
    return row[name] == "True" if name == "normalize_advantage" else float(row[name])


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A scripted population run killed after its checkpoint at update CHECKPOINT_AT (it saves no
    later one but logs every update): its files, and its search state as it saved it."""
    out = tmp_path_factory.mktemp("pbt") / "run"
    saved = {}
    real_save = pbt.PopulationRun.save

    def save_then_die_later(run, update, wall_s):
        if update == CHECKPOINT_AT:
            s = run.search
            saved.update(update=update, wall_s=wall_s, hps=s.hp_host(), scores=s.scores.copy(),
                         start_scores=s.start_scores.copy(), history=copy.deepcopy(s.history),
                         key=np.asarray(jax.random.key_data(s.key)), rng=copy.deepcopy(s.rng.bit_generator.state),
                         params=distributed.fetch(run.runners.params),
                         recent=distributed.fetch((run.runners.recent_return, run.runners.recent_count)))  # fmt: skip
            real_save(run, update, wall_s)

    with pytest.MonkeyPatch.context() as mp:
        _script(mp)
        mp.setattr(pbt.PopulationRun, "save", save_then_die_later)
        pbt.train_population(CFG, out, ckpt_minutes=0.0, log=lambda *_: None)
    assert saved, "no checkpoint at update CHECKPOINT_AT"
    return SimpleNamespace(out=out, saved=saved, lines={name: (out / name).read_text().splitlines() for name in CSVS})


@pytest.mark.slow
def test_rounds_on_scripted_scores_copy_from_the_best_and_record_what_they_did(killed):
    rows = _rows(killed.lines["population.csv"])
    r0, r2, r4, r6 = (_round(rows, u) for u in (0, 2, 4, 6))
    for r, scores, start, donors in ((r2, [0.2, 0.1, 0.8, 0.5], [0.2, 0.8, 0.8, 0.5], [-1, 2, -1, -1]),
                                     (r4, [0.3, 0.7, 0.6, 0.5], [0.7, 0.7, 0.6, 0.5], [1, -1, -1, -1]),
                                     (r6, [0.9, 0.4, 0.6, 0.35], [0.9, 0.4, 0.6, 0.9], [-1, -1, -1, 0])):  # fmt: skip
        np.testing.assert_allclose([float(x["score"]) for x in r], scores, rtol=1e-6)
        # the next interval's start score: a copy's is its donor's
        np.testing.assert_allclose([float(x["start_score"]) for x in r], start, rtol=1e-6)
        assert [int(x["donor"]) for x in r] == donors
    # round 2 (PBT's explore): agent 1 takes agent 2's hyperparameters times 0.8 or 1.25; the rest keep theirs
    for name in HYPER_FIELDS:
        assert [_hp(x, name) for x in r2[::2] + r2[3:]] == [_hp(x, name) for x in r0[::2] + r0[3:]], name
        donor = _hp(r0[2], name)
        if name in CATEGORICAL:
            assert _hp(r2[1], name) == donor, name
        else:
            assert np.float32(_hp(r2[1], name)) in (_clip_times(donor, 0.8, name), _clip_times(donor, 1.25, name)), name
    # round 4 (PB2, from the second round on): agent 0's continuous values are the proposal from both intervals'
    # records, its categorical ones agent 1's; PB2's rng is still fresh (round 2 drew nothing)
    history = killed.saved["history"]
    assert [h["t"] for h in history] == [2 * BATCH] * 4 + [4 * BATCH] * 4
    assert [h["hp"] for h in history] == [{n: _hp(x, n) for n in HYPER_FIELDS} for x in r0 + r2]  # what each used
    np.testing.assert_allclose([h["gain"] for h in history], [0.2, 0.1, 0.8, 0.5, 0.1, -0.1, -0.2, 0.0], atol=1e-6)
    pick = pbt.pb2_propose(history, 4 * BATCH, 1, np.random.default_rng(TINY.seed))[0]
    for name in HYPER_FIELDS:
        if name in CATEGORICAL:
            assert _hp(r4[0], name) == _hp(r2[1], name), name
        else:
            assert _hp(r4[0], name) == float(np.float32(pick[name])), name
        assert [_hp(x, name) for x in r4[1:]] == [_hp(x, name) for x in r2[1:]], name
    # the parameters went with the copies: agent 1 took 2's, then agent 0 took 1's
    for leaf in jax.tree.leaves(killed.saved["params"]):
        assert np.array_equal(np.asarray(leaf).reshape(4, -1)[:, 0], [2, 2, 2, 3])


def test_a_copy_keeps_its_donors_score_until_it_has_recent_episodes_of_its_own(killed):
    curve = _rows(killed.lines["curve.csv"])
    assert [int(r["update"]) for r in curve] == list(range(1, TINY.num_updates + 1))
    score = lambda u, a: float(curve[u - 1][f"return_{a}"])  # noqa: E731
    assert [score(1, a) for a in range(4)] == [0.0] * 4  # half of RECENT episodes: the start score, 0
    np.testing.assert_allclose([score(2, a) for a in range(4)], [0.2, 0.1, 0.8, 0.5], rtol=1e-6)
    # agent 1 copied agent 2 at update 2: its own 1.0s of update 3 are too few, it keeps 2's 0.8; then its own
    np.testing.assert_allclose([score(3, 1), score(4, 1)], [0.8, 0.7], rtol=1e-6)
    np.testing.assert_allclose([score(3, a) for a in (0, 2, 3)], [0.25, 0.7, 0.5], rtol=1e-6)  # the others: their own
    np.testing.assert_allclose([score(5, 0), score(6, 0)], [0.7, 0.9], rtol=1e-6)  # agent 0 after copying agent 1


def _resume(killed, tmp_path, log=lambda *_: None) -> pbt.PopulationRun:
    """A PopulationRun resumed in a copy of the killed run's folder."""
    out = tmp_path / "run"
    shutil.copytree(killed.out, out)
    return pbt.PopulationRun(CFG, out, resume=True, num_devices=None, log=log)


def test_resume_restores_the_saved_search_state_and_cuts_the_later_curve_rows(killed, tmp_path, monkeypatch):
    _script(monkeypatch)
    saved, u = killed.saved, CHECKPOINT_AT
    run = _resume(killed, tmp_path)
    out = run.folder.out
    try:
        s = run.search
        assert (run.start_update, run.wall0) == (u, saved["wall_s"])
        restored_hps = s.hp_host()
        for name in HYPER_FIELDS:
            assert restored_hps[name].dtype == saved["hps"][name].dtype, name
            assert np.array_equal(restored_hps[name], saved["hps"][name]), name
        np.testing.assert_allclose(saved["scores"], [0.7, 0.4, 0.6, 0.5], rtol=1e-6)  # not a fresh run's zeros
        assert np.array_equal(s.scores, saved["scores"]) and np.array_equal(s.start_scores, saved["start_scores"])
        assert s.history == saved["history"] and len(s.history) == 8
        assert np.array_equal(np.asarray(jax.random.key_data(s.key)), saved["key"])
        # PB2's numpy generator and every agent's recent episodes are as saved, not re-seeded or emptied
        assert s.rng.bit_generator.state == saved["rng"]
        assert s.rng.bit_generator.state != np.random.default_rng([TINY.seed, u]).bit_generator.state
        for got, want in zip(distributed.fetch((run.runners.recent_return, run.runners.recent_count)), saved["recent"]):
            assert np.array_equal(got, want)
        assert int(np.asarray(saved["recent"][1]).min()) > 0  # the buffers were not empty: the check can fail
        restored = jax.tree.leaves(distributed.fetch(run.runners.params))
        for leaf, before in zip(restored, jax.tree.leaves(saved["params"]), strict=True):
            assert np.array_equal(leaf, before)  # agents 0-3: 2 2 2 3, not a fresh 0 1 2 3
        assert np.all(np.asarray(run.runners.update) == u)
        # the curve rows logged after the checkpoint are gone, the rest are as the killed run wrote them
        assert (out / "curve.csv").read_text().splitlines() == killed.lines["curve.csv"][: 1 + u]
    finally:
        run.folder.close()


def test_resume_keeps_the_population_rows_up_to_the_checkpoint(killed, tmp_path, monkeypatch):
    _script(monkeypatch)
    lines = []
    run = _resume(killed, tmp_path, log=lines.append)
    run.folder.close()
    kept = (run.folder.out / "population.csv").read_text().splitlines()
    assert kept == killed.lines["population.csv"][: 1 + 3 * CFG.population]  # rounds 0, 2, 4; not 6
    assert not [line for line in lines if "warning" in line], lines


@pytest.mark.slow
def test_a_resumed_run_logs_what_the_uninterrupted_run_logged(killed, tmp_path, monkeypatch):
    """Resumed at the checkpoint and run to the end, the population's rounds (scores, donors, PB2's picks) and
    curve are the killed run's, which logged every update: the resume is exact."""
    _script(monkeypatch)
    out = tmp_path / "run"
    shutil.copytree(killed.out, out)
    pbt.train_population(CFG, out, resume=True, ckpt_minutes=0.0, log=lambda *_: None)
    assert (out / "population.csv").read_text().splitlines() == killed.lines["population.csv"]

    def timeless(lines):  # wall-clock columns differ between any two runs
        rows = _rows(lines)
        return [{k: v for k, v in r.items() if k not in ("wall_s", "steps_per_s")} for r in rows]

    assert timeless((out / "curve.csv").read_text().splitlines()) == timeless(killed.lines["curve.csv"])
