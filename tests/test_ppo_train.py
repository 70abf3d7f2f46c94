"""PPO end to end on a tiny budget: it learns goto_goal in a 1-room world clearly above a random
policy on the same eval episodes; the run writes its curve, plot and checkpoint; an
interrupted run resumes and its step count continues; the evaluate CLI reads the checkpoint.

One short run (module fixture, ~100k env steps) serves every test here, and the resumed run
reuses its compiled update (same config, same process).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal

import jax
import numpy as np
import pytest

import jaxgrid
from train import checkpoint as ckpt
from train import evaluate as ev
from train.network import init_params
from train.ppo import PPO, PPOConfig, TrainingDiverged, train
from train.update_loop import _check_finite

TINY = PPOConfig(
    task="goto_goal", room_counts=(1,), total_steps=100_000, num_envs=128, num_steps=16, num_minibatches=2,
    lr_init=2e-3, lr_final=1e-3, pool_size=512, pool_refresh=64, seed=0,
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


def test_nonfinite_loss_names_the_update():
    n = 4
    metrics = {k: np.zeros(n) for k in ("total_loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac",
                                        "grad_norm", "explained_var")}  # fmt: skip
    _check_finite(PPO, metrics, 10, TINY)  # all finite: no error
    metrics["v_loss"][2] = np.nan
    with pytest.raises(TrainingDiverged, match=r"non-finite loss in update 13 \("):
        _check_finite(PPO, metrics, 10, TINY)
