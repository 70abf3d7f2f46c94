"""PPO end to end on a tiny budget: it learns goto_goal in a 1-room world clearly above a random
policy on the same eval episodes; the run writes its curve, plot and checkpoint; an
interrupted run resumes and its step count continues, bit for bit as if never stopped; the
evaluate CLI reads the checkpoint.

One short run (module fixture, ~100k env steps) serves most tests here; the resumed runs and
the exact-resume runs reuse its compiled update (same config, same process).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal

import jax
import numpy as np
import optax
import pytest
from tiny_nets import FAST_NET

import jaxgrid
from train import checkpoint as ckpt
from train import evaluate as ev
from train.network import init_params
from train.ppo import PPO, PPOConfig, TrainingDiverged, learning_rate, make_mesh, make_update, train
from train.ppo_update import runner_state
from train.update_loop import _check_finite

TINY = PPOConfig(
    task="goto_goal", room_counts=(1,), total_steps=100_000, num_envs=128, num_steps=16, num_minibatches=2,
    lr_init=2e-3, lr_final=1e-3, pool_size=512, pool_refresh=64, seed=0, network=FAST_NET,
)  # fmt: skip
# 100k, not 80k: at 80k the greedy policy's eval ranged 4-21 over seeds 0-2 (training is chaotic in the
# float rounding, so any change to the network's arithmetic moves it); at 100k it gave 17-23
STOP_SHORT = 2  # updates the first call leaves for the resumed one
ONE_ROOM = jaxgrid.params_for_task("goto_goal", room_counts=(1,))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo") / "goto_goal"
    lines = []
    metrics = train(TINY, out, log=lines.append, log_seconds=0.0, stop_after_updates=TINY.num_updates - STOP_SHORT)
    return out, metrics, lines


@pytest.mark.slow
def test_learns_goto_goal_above_random(run):
    out, _, _ = run
    model = ev.evaluate("model", "goto_goal", 200, out, env_params=ONE_ROOM)["rows"][0]
    rand = ev.evaluate("random", "goto_goal", 200, env_params=ONE_ROOM)["rows"][0]
    # random: ~0.5 (a random `done` ends most episodes within a few steps); the tiny run: ~17-23
    assert rand["reward_x100"] < 2.0
    assert model["reward_x100"] > rand["reward_x100"] + 5.0, (model, rand)
    assert model["reward_ci"][0] > rand["reward_ci"][1], (model, rand)
    assert model["success_pct"] > rand["success_pct"] + 5.0


@pytest.mark.slow
def test_run_writes_curve_plot_and_checkpoint(run):
    out, metrics, lines = run
    assert (out / "curve.png").stat().st_size > 1000
    with open(out / "curve.csv") as f:
        rows = list(csv.DictReader(f))
    done = TINY.num_updates - STOP_SHORT
    assert [int(r["update"]) for r in rows] == list(range(1, done + 1))
    assert int(rows[-1]["env_steps"]) == done * TINY.batch_size == metrics["env_steps"]
    assert all(np.isfinite(float(r["total_loss"])) for r in rows)
    # the progress line names steps, speed, the running return and the loss terms
    progress = [line for line in lines if "return100" in line]
    assert "compiling" in progress[0] and "steps/s" in progress[-1]
    assert all(k in progress[-1] for k in ("steps", "return100", "pg", "vf", "ent", "kl"))
    step_dir = ckpt.latest_step_dir(out)
    assert step_dir.name == str(done * TINY.batch_size)
    saved = ckpt.load(out)
    assert saved.meta["update"] == done
    assert PPOConfig.from_dict(saved.config["ppo"]) == TINY


@pytest.mark.slow
def test_resume_continues_the_step_count(run, tmp_path):
    out, _, _ = run
    copy = tmp_path / "resumed"
    shutil.copytree(out, copy)
    before = ckpt.load(copy)
    lines = []
    metrics = train(TINY, copy, resume=True, log=lines.append, log_seconds=0.0)
    assert any(f"at update {TINY.num_updates - STOP_SHORT}" in line for line in lines), lines
    assert metrics["env_steps"] == TINY.num_updates * TINY.batch_size
    after = ckpt.load(copy)
    assert after.meta["update"] == TINY.num_updates
    assert after.meta["wall_s"] > before.meta["wall_s"]
    with open(copy / "curve.csv") as f:
        updates = [int(r["update"]) for r in csv.DictReader(f)]
    assert updates == list(range(1, TINY.num_updates + 1))  # continuous, no duplicates
    # the parameters moved on from the interrupted run's
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(jax.tree.leaves(before.params), jax.tree.leaves(after.params))]
    assert max(moved) > 0


@pytest.mark.slow
def test_resume_of_a_finished_run_changes_nothing(run, tmp_path):
    out, _, _ = run
    copy = tmp_path / "finished"
    shutil.copytree(out, copy)
    train(TINY, copy, resume=True, log=lambda s: None)
    steps = ckpt.latest_step_dir(copy).name
    train(TINY, copy, resume=True, log=lambda s: None)  # nothing left to do
    assert ckpt.latest_step_dir(copy).name == steps


@pytest.mark.slow
def test_evaluate_cli_on_the_checkpoint(run, tmp_path, capsys):
    out, _, _ = run
    report = tmp_path / "eval.json"
    assert ev.main([str(out), "--episodes", "200", "--rooms", "1", "--json", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "goto_goal" in printed and "reward x100" in printed and "success %" in printed
    data = json.loads(report.read_text())
    assert data["task"] == "goto_goal" and data["episodes"] == 200 and len(data["raw"]["reward"]) == 200
    row = data["rows"][0]
    assert row["reward_ci"][0] <= row["reward_x100"] <= row["reward_ci"][1]
    # the failures split into timeouts and early ends, from the episodes themselves
    reward, length = np.array(data["raw"]["reward"]), np.array(data["raw"]["length"])
    max_steps = jaxgrid.params_for_task("goto_goal").max_steps
    assert row["timeout_pct"] == pytest.approx(100 * np.mean((reward == 0) & (length == max_steps)))
    assert row["success_pct"] + row["timeout_pct"] + row["ended_early_pct"] == pytest.approx(100)
    assert "timeout %" in printed and "ended early %" in printed


@pytest.mark.slow
def test_init_from_fine_tunes_the_checkpoint(run, tmp_path):
    out, _, _ = run
    lines = []
    train(TINY, tmp_path / "ft", init_from=str(out), stop_after_updates=1, log=lines.append)
    assert any(line.startswith("[goto_goal] initialised from") for line in lines), lines
    tuned = ckpt.load(tmp_path / "ft")
    assert tuned.meta["update"] == 1  # a fresh run: step count and optimiser start at zero
    source = ckpt.load(out).params
    fresh = init_params(jax.random.split(jax.random.key(TINY.seed), 3)[0])[1]
    dist = lambda a, b: max(float(np.abs(np.asarray(x) - np.asarray(y)).max())  # noqa: E731
                            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert dist(tuned.params, source) < 0.1 < dist(tuned.params, fresh)


@pytest.mark.slow
def test_sigterm_stops_after_the_update_with_a_checkpoint(run, tmp_path):
    out, _, _ = run
    copy = tmp_path / "killed"
    shutil.copytree(out, copy)
    start = ckpt.load(copy).meta["update"]
    lines = []

    def log(line):  # a `kill` arriving right after the first resumed update
        lines.append(line)
        if "return100" in line and not any("SIGTERM" in x for x in lines):
            os.kill(os.getpid(), signal.SIGTERM)

    train(TINY, copy, resume=True, log=log, log_seconds=0.0)
    assert any("SIGTERM" in line for line in lines), lines
    assert ckpt.load(copy).meta["update"] == start + 1
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is put back


# --- exact resume: stopped at CUT, resumed for MORE updates == MORE + CUT updates in one go ---------

CUT, MORE = 4, 2
RUN_COLUMNS = set(PPO.columns) - {"wall_s", "steps_per_s"}  # the host's timings differ between runs


@pytest.fixture(scope="module")
def cut_runs(tmp_path_factory):
    """(uninterrupted run, the run stopped at CUT and resumed, a copy of it at CUT, the resume's log)."""
    root = tmp_path_factory.mktemp("exact")
    train(TINY, root / "straight", stop_after_updates=CUT + MORE, log=lambda s: None)
    train(TINY, root / "cut", stop_after_updates=CUT, log=lambda s: None)
    shutil.copytree(root / "cut", root / "at_cut")
    lines = []
    train(TINY, root / "cut", resume=True, stop_after_updates=MORE, log=lines.append, log_seconds=0.0)
    return root / "straight", root / "cut", root / "at_cut", lines


def full_state(run_dir):
    fns = make_update(TINY, make_mesh())
    params_like, opt_like = fns.abstract_state()
    template = fns.abstract_runner()
    return ckpt.load(run_dir, params_like=params_like, opt_state_like=opt_like,
                     run_state_like=jax.eval_shape(runner_state, template))  # fmt: skip


def curve_rows(run_dir):
    with open(run_dir / "curve.csv") as f:
        return [{k: v for k, v in r.items() if k in RUN_COLUMNS} for r in csv.DictReader(f)]


def assert_same_tree(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def schedule_counts(opt_state):
    return [int(c) for _, c in optax.tree_utils.tree_get_all_with_path(opt_state, "count")]


@pytest.mark.slow
def test_two_interruptions_at_other_points_end_bit_for_bit_where_the_straight_run_does(cut_runs, tmp_path):
    """Stopped after update 1 and again after update 3, resumed each time: the same final state and rows."""
    straight, out = cut_runs[0], tmp_path / "twice"
    for stops, resume in ((1, False), (2, True), (CUT + MORE - 3, True)):
        train(TINY, out, resume=resume, stop_after_updates=stops, log=lambda s: None)
    a, b = full_state(straight), full_state(out)
    assert b.meta["update"] == CUT + MORE
    for x, y in ((a.params, b.params), (a.opt_state, b.opt_state), (a.run_state, b.run_state)):
        assert_same_tree(x, y)
    assert curve_rows(out) == curve_rows(straight)


@pytest.mark.slow
def test_a_resumed_run_equals_the_uninterrupted_one_bit_for_bit(cut_runs):
    straight, resumed, _, lines = cut_runs
    assert any(f"at update {CUT} " in line for line in lines), lines
    assert not any("fresh layouts" in line for line in lines), lines
    a, b = full_state(straight), full_state(resumed)
    assert a.meta["update"] == b.meta["update"] == CUT + MORE
    assert_same_tree(a.params, b.params)
    assert_same_tree(a.opt_state, b.opt_state)
    assert_same_tree(a.run_state, b.run_state)  # envs, pool, key, episode statistics
    rows_a, rows_b = curve_rows(straight), curve_rows(resumed)
    assert [int(r["update"]) for r in rows_b] == list(range(1, CUT + MORE + 1))
    assert rows_b[CUT:] == rows_a[CUT:]  # every loss, return and episode count after the cut, to the last digit


@pytest.mark.slow
def test_the_resumed_run_continues_the_learning_rate_schedule(cut_runs):
    straight, resumed, at_cut, _ = cut_runs
    first_resumed = curve_rows(resumed)[CUT]
    assert int(first_resumed["update"]) == CUT + 1
    assert first_resumed["lr"] == curve_rows(straight)[CUT]["lr"]
    assert float(first_resumed["lr"]) < TINY.lr_init  # a schedule restarted at update 0 would log lr_init
    # the optimiser's own schedule position (Adam's and the schedule's step counts) went on from the cut
    steps = TINY.num_epochs * TINY.num_minibatches
    assert schedule_counts(full_state(at_cut).opt_state) == [CUT * steps] * 2
    assert schedule_counts(full_state(resumed).opt_state) == [(CUT + MORE) * steps] * 2
    assert float(learning_rate(TINY, CUT, TINY.num_updates)) == pytest.approx(float(first_resumed["lr"]))


@pytest.mark.slow
def test_a_checkpoint_without_run_state_resumes_on_fresh_layouts(cut_runs, tmp_path):
    straight, _, at_cut, _ = cut_runs
    old = tmp_path / "old"
    shutil.copytree(at_cut, old)
    step_dir = ckpt.latest_step_dir(old)
    shutil.rmtree(step_dir / "run_state")  # as saved before run states existed
    ckpt.write_checksums(step_dir)
    lines = []
    train(TINY, old, resume=True, stop_after_updates=MORE, log=lines.append)
    assert sum("holds no run state" in line and "the envs restart on fresh layouts" in line for line in lines) == 1
    rows_old, rows_straight = curve_rows(old)[CUT:], curve_rows(straight)[CUT:]
    assert [r["lr"] for r in rows_old] == [r["lr"] for r in rows_straight]  # the schedule still goes on
    # fresh envs make other episodes, so the exact-resume comparison sees a resume that drops the run state
    assert rows_old != rows_straight
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(jax.tree.leaves(ckpt.load(old).params),
                                                                      jax.tree.leaves(ckpt.load(straight).params))]
    assert max(moved) > 0


def test_nonfinite_loss_names_the_update():
    n = 4
    metrics = {k: np.zeros(n) for k in ("total_loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac",
                                        "grad_norm", "explained_var")}  # fmt: skip
    _check_finite(PPO, metrics, 10, TINY)  # all finite: no error
    metrics["v_loss"][2] = np.nan
    with pytest.raises(TrainingDiverged, match=r"non-finite loss in update 13 \("):
        _check_finite(PPO, metrics, 10, TINY)
