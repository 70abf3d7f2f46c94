"""train/run_folder.py: the host-loop bookkeeping every trainer shares: stopping on a signal (with
the exit code and the previous handler restored), the time limit, ETA, the refusal of a used
folder, CSV rows cut on resume, and the run metadata."""

from __future__ import annotations

import csv
import json
import os
import signal
import time

import pytest

from train import checkpoint as ckpt
from train.run_folder import HostLoop, RunFolder, run_metadata


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_the_loop_after_the_current_step(sig, code):
    lines = []
    before = signal.getsignal(sig)
    with HostLoop("[t]", total=10, log=lines.append) as loop:
        while loop.running():
            loop.advance(1, 100, 0.01)
            if loop.done == 3:
                os.kill(os.getpid(), sig)
    assert loop.done == 3 and loop.stop_reason == signal.Signals(sig).name and loop.exit_code == code
    assert any(signal.Signals(sig).name in line for line in lines)
    assert signal.getsignal(sig) is before


def test_a_second_ctrl_c_interrupts_at_once():
    with pytest.raises(KeyboardInterrupt):
        with HostLoop("[t]", total=10, log=lambda _: None):
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)


def test_time_limit_and_done():
    loop = HostLoop("[t]", total=5, time_limit_s=0.0, log=lambda _: None)
    assert not loop.running() and loop.stop_reason == "time limit" and loop.exit_code == 0
    loop = HostLoop("[t]", total=2, done=2, log=lambda _: None)
    assert not loop.running() and loop.stop_reason is None


def test_rate_skips_the_compiling_call_and_eta():
    loop = HostLoop("[t]", total=12, log=lambda _: None)
    loop.advance(1, 1000, 50.0)  # compiles: not timed
    assert loop.rate is None and loop.eta(1000) == ""
    loop.advance(1, 1000, 1.0)
    assert loop.rate == 1000.0
    assert loop.eta(1000) == "ETA 0m10s"
    loop.total = 3602
    assert loop.eta(1000) == "ETA 1h00m"


def test_checkpoint_timer():
    loop = HostLoop("[t]", total=5, ckpt_minutes=0.0, log=lambda _: None)
    assert loop.checkpoint_due()
    loop.done = 5
    assert not loop.checkpoint_due()  # the final save is the trainer's
    loop = HostLoop("[t]", total=5, ckpt_minutes=10.0, log=lambda _: None)
    assert not loop.checkpoint_due()


def test_plot_timer_draws_the_first_time_then_at_most_every_plot_seconds(monkeypatch):
    from train import run_folder

    now = [100.0]
    monkeypatch.setattr(run_folder.time, "perf_counter", lambda: now[0])
    loop = HostLoop("[t]", total=5, ckpt_minutes=0.0, log=lambda _: None)
    assert loop.plot_due()
    now[0] += run_folder.PLOT_SECONDS - 1
    assert not loop.plot_due()
    now[0] += 1
    assert loop.plot_due() and not loop.plot_due()


def test_a_stop_right_after_a_periodic_checkpoint_does_not_save_the_step_again():
    """A signal after the periodic save of step 2: the closing save would write step 2 twice (orbax refuses)."""
    loop = HostLoop("[t]", total=5, ckpt_minutes=0.0, log=lambda _: None)
    assert not loop.final_save_due(start=0)  # nothing done
    loop.advance(2, 2, 1.0)
    assert loop.final_save_due(start=0)
    assert loop.checkpoint_due()
    assert not loop.final_save_due(start=0)
    loop.advance(1, 1, 1.0)
    assert loop.final_save_due(start=0) and not loop.final_save_due(start=3)


def test_a_used_folder_is_refused_and_stale_csvs_set_aside(tmp_path):
    lines = []
    folder = RunFolder(tmp_path / "run", "[t]", log=lines.append)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "curve.csv").write_text("a\n1\n")
    (tmp_path / "run" / "population.csv").write_text("a\n")  # a header only: nothing to keep
    folder.start_fresh(csv_names=("curve.csv", "population.csv"))
    assert not (tmp_path / "run" / "curve.csv").exists() and not (tmp_path / "run" / "population.csv").exists()
    assert (tmp_path / "run" / "curve.csv.bak").read_text() == "a\n1\n" and len(lines) == 1
    (tmp_path / "run" / "last").mkdir()
    with pytest.raises(ckpt.CheckpointError, match="already holds checkpoints"):
        folder.start_fresh(also_refuse=("last",))
    with pytest.raises(ckpt.CheckpointError, match="--resume: no checkpoint under"):
        folder.resume_step()


def test_csv_rows_header_once_and_cut(tmp_path):
    folder = RunFolder(tmp_path, "[t]")
    log = folder.csv("curve.csv", ("update", "x"))
    log.write(dict(update=1, x=0.5), dict(update=2, x=0.25))
    folder.close()
    log = folder.csv("curve.csv", ("update", "x"))
    log.write(dict(update=3, x=0.1))
    folder.close()
    folder.cut_csv("curve.csv", "update", 2)
    with open(tmp_path / "curve.csv") as f:
        assert [r["update"] for r in csv.DictReader(f)] == ["1", "2"]


def test_config_json_carries_the_run_metadata(tmp_path):
    RunFolder(tmp_path / "r", "[t]").write_config(dict(ppo={"task": "toggle"}))
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert config["ppo"] == {"task": "toggle"}
    run = config["run"]
    assert set(run) >= {"git_commit", "python", "packages", "started"} and run["packages"]["jax"]
    meta = run_metadata()
    assert meta["git_commit"] is None or len(meta["git_commit"]) == 40
    assert time.strptime(meta["started"][:10], "%Y-%m-%d")
