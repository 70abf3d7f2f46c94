"""Fault injection (issue 23): bit flips in a checkpoint's parameters, optimiser state and meta
data are caught by the checksums; `--resume` falls back to the newest valid step; evaluate names
the corrupt step; torn CSV rows are dropped on resume; CSVs without a checkpoint are kept; an
unwritable --out fails before compiling; the planner CLI with an unwritable cache, a closed
stdin and a huge mission line; a real PPO run killed (-9) or signalled at a random point resumes to the
uninterrupted run's end, bit for bit. Every fault gives one line and the documented exit code.
The env's input checks are in tests/test_env.py."""

from __future__ import annotations

import csv
import io
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_nets import TINY_NET_FLAGS

from planner import __main__ as planner_cli
from planner.base import PlanResult
from planner.cache import PlanCache
from planner.paper import DATA_DIR
from train import checkpoint as ckpt
from train import evaluate as ev
from train import ppo
from train.executors import load_model
from train.network import init_params
from train.run_folder import CsvLog, RunFolder

ROOT = Path(__file__).resolve().parent.parent
CFG = ppo.PPOConfig(task="toggle", num_envs=64, num_steps=8, num_minibatches=2, total_steps=3 * 4096)
SCENE = DATA_DIR / "multi_6.txt"


@pytest.fixture(scope="module")
def state():
    _, params = init_params(jax.random.key(1))
    return params, ppo.make_optimizer(CFG).init(params)


def save(run: Path, state, step: int = 4096) -> Path:
    params, opt_state = state
    config = dict(network=CFG.network.to_dict(), ppo=CFG.to_dict(), task=CFG.task)
    meta = dict(update=step // CFG.batch_size, key=[0, 1], wall_s=1.0)
    return ckpt.save(run / ckpt.CKPT_DIR, step, params, config, meta, opt_state=opt_state)


def flip_bit(step_dir: Path, item: str) -> str:
    """Flip one bit in the middle of the item's largest file (its array data); -> the file's name
    relative to the step directory."""
    target = max((p for p in (step_dir / item).rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x10
    target.write_bytes(bytes(data))
    return target.relative_to(step_dir).as_posix()


def abstract_state():
    return ppo.make_update(CFG).abstract_state()


# --- checkpoints ---------------------------------------------------------------------------


@pytest.mark.slow
def test_a_bit_flip_in_the_params_is_caught_and_evaluate_names_the_step(tmp_path, state, capsys):
    step_dir = save(tmp_path / "run", state)
    assert ckpt.verify(step_dir) is True
    bad = flip_bit(step_dir, "params")
    message = f"corrupt or unreadable checkpoint at {step_dir} (step 4096): {bad} fails its SHA-256 checksum"
    with pytest.raises(ckpt.CheckpointError) as err:
        ckpt.load(step_dir)
    assert str(err.value) == message
    with pytest.raises(ckpt.CheckpointError, match="step 4096"):
        load_model(tmp_path / "run")  # the executors' loader, as benchmarks and the plan loop use it
    assert ev.main([str(tmp_path / "run"), "--task", "toggle", "--episodes", "2"]) == 2
    assert capsys.readouterr().err.splitlines() == [f"error: {message}"]


def test_a_bit_flip_in_the_optimiser_state_stops_resume_not_evaluation(tmp_path, state):
    step_dir = save(tmp_path / "run", state)
    bad = flip_bit(step_dir, "opt_state")
    like_p, like_o = abstract_state()
    with pytest.raises(ckpt.CheckpointError, match=f"{bad} fails its SHA-256 checksum"):
        ckpt.load(step_dir, params_like=like_p, opt_state_like=like_o)
    assert ckpt.load(step_dir).meta["env_steps"] == 4096  # the parameters alone are intact


def test_a_changed_meta_file_or_checksum_list_is_caught(tmp_path, state):
    step_dir = save(tmp_path / "a", state)
    meta = step_dir / "meta" / "metadata"
    meta.write_text(meta.read_text().replace("4096", "8192"))  # still valid JSON, a different step count
    with pytest.raises(ckpt.CheckpointError, match="meta/metadata fails its SHA-256 checksum"):
        ckpt.load(step_dir)
    step_dir = save(tmp_path / "b", state)
    (step_dir / ckpt.CHECKSUMS).write_text("{trunc")
    with pytest.raises(ckpt.CheckpointError, match="sha256.json is unreadable"):
        ckpt.load(step_dir)


def test_resume_falls_back_to_the_newest_valid_step(tmp_path, state):
    run = tmp_path / "run"
    for step in (4096, 8192, 12288):
        save(run, state, step)
    flip_bit(run / "ckpt" / "12288", "params")
    flip_bit(run / "ckpt" / "8192", "opt_state")
    assert ckpt.resume_step_dir(run).name == "4096"
    lines = []
    folder = RunFolder(run, "[toggle]", log=lines.append)
    assert folder.resume_step().name == "4096"
    assert len(lines) == 1 and lines[0].startswith(f"[toggle] warning: corrupt or unreadable checkpoint at {run / 'ckpt' / '12288'}")
    assert lines[0].endswith("and 1 more corrupt step(s); resuming from step 4096, the newest valid one "
                             "(corrupt steps are renamed corrupt-<step>)")  # fmt: skip
    assert sorted(p.name for p in (run / "ckpt").iterdir()) == ["4096", "corrupt-12288", "corrupt-8192"]
    like_p, like_o = abstract_state()
    assert ckpt.load(folder.resume_step(), params_like=like_p, opt_state_like=like_o).meta["update"] == 8
    save(run, state, 8192)  # the resumed run saves that step again
    assert ckpt.resume_step_dir(run).name == "8192"
    # every step corrupt: --resume refuses, naming the folder
    flip_bit(run / "ckpt" / "8192", "params")
    flip_bit(run / "ckpt" / "4096", "params")
    with pytest.raises(ckpt.CheckpointError, match=f"--resume: no valid checkpoint under {run / 'ckpt'}: every step is corrupt"):
        ckpt.resume_step_dir(run)


def test_ppo_resume_refuses_when_every_step_is_corrupt(tmp_path, state, capsys):
    flip_bit(save(tmp_path / "run", state), "meta")
    assert ppo.main(["--task", "toggle", "--out", str(tmp_path / "run"), "--resume"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: --resume: no valid checkpoint under {tmp_path / 'run' / 'ckpt'}")


def test_checkpoints_saved_before_checksums_still_load(tmp_path, state):
    step_dir = save(tmp_path / "run", state)
    (step_dir / ckpt.CHECKSUMS).unlink()
    assert ckpt.verify(step_dir) is False and ckpt.resume_step_dir(tmp_path / "run") == step_dir
    assert ckpt.load(step_dir).meta["env_steps"] == 4096
    committed = ckpt.resolve(ROOT / "checkpoints" / "goto_goal_ft")
    assert ckpt.verify(committed) is False  # committed before checksums: loaded unverified, checked finite
    assert ckpt.load(committed).meta["env_steps"] > 0


@pytest.mark.slow  # compiles the env pool of a resumed run (~30 s on 2 cores)
def test_ppo_cli_resumes_from_the_older_step_and_drops_a_torn_row(tmp_path, state, capsys):
    run = tmp_path / "run"
    for step in (4096, 8192):
        save(run, state, step)
    flip_bit(run / "ckpt" / "8192", "params")
    rows = [{k: (u * CFG.batch_size if k == "env_steps" else u if k == "update" else 0.5) for k in ppo.CSV_FIELDS}
            for u in range(1, 17)]  # fmt: skip
    write_csv(run / "curve.csv", rows, torn="16")
    assert ppo.main(["--task", "toggle", "--out", str(run), "--resume", "--steps", "4096"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("[toggle] warning: corrupt or unreadable checkpoint at") and "resuming from step 4096" in out[0]
    assert out[1] == f"[toggle] warning: {run / 'curve.csv'}: dropped 1 torn or garbled row(s) (line 18)"
    assert [r["update"] for r in csv.DictReader(open(run / "curve.csv"))] == [str(u) for u in range(1, 9)]


# --- CSV rows ------------------------------------------------------------------------------


def write_csv(path: Path, rows: list[dict], torn: str = "") -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
        f.write(torn)


@pytest.mark.parametrize("torn", ["16", "161,41", "17,1.5,x", "\x00\x00\x00", "18,1.0,2.0,3.0,4.0"])
def test_a_torn_last_row_is_dropped_on_resume_with_one_warning(tmp_path, torn):
    rows = [dict(update=u, env_steps=512 * u, x=0.5, y=1.0) for u in range(1, 6)]
    write_csv(tmp_path / "curve.csv", rows, torn)
    lines = []
    folder = RunFolder(tmp_path, "[t]", log=lines.append)
    folder.cut_csv("curve.csv", "env_steps", 512 * 4)
    assert lines == [f"[t] warning: {tmp_path / 'curve.csv'}: dropped 1 torn or garbled row(s) (line 7)"]
    log = folder.csv("curve.csv", ("update", "env_steps", "x", "y"))  # the resumed run appends whole rows
    log.write(dict(update=5, env_steps=2560, x=0.25, y=2.0))
    folder.close()
    col = ppo.curves.read_columns(tmp_path / "curve.csv")
    assert col["update"].tolist() == [1, 2, 3, 4, 5] and col["x"].tolist() == [0.5] * 4 + [0.25]


def test_the_plot_reader_skips_torn_rows(tmp_path):
    write_csv(tmp_path / "c.csv", [dict(a=1, b=2), dict(a=3, b=4)], "5")
    assert ppo.curves.read_columns(tmp_path / "c.csv")["b"].tolist() == [2, 4]


def test_csv_rows_are_appended_whole(tmp_path):
    log = CsvLog(tmp_path / "c.csv", ("a", "b"))
    log.write(dict(a=1, b=2), dict(a=3, b=4))  # the file is complete on disk before close
    assert (tmp_path / "c.csv").read_bytes() == b"a,b\r\n1,2\r\n3,4\r\n"
    log.close()


def test_csvs_of_a_run_without_a_checkpoint_are_kept_as_bak(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for attempt in range(2):
        (run / "curve.csv").write_text(f"update\n{attempt}\n")
        (run / "population.csv").write_text("update\n")  # a header only: nothing to keep
        lines = []
        RunFolder(run, "[pbt]", log=lines.append).start_fresh(csv_names=("curve.csv", "population.csv"))
        assert lines == [f"[pbt] {run / 'curve.csv'} holds rows of an earlier run that saved no checkpoint; kept as "
                         f"{'curve.csv.bak' if attempt == 0 else 'curve.csv.bak.1'}"]  # fmt: skip
    assert sorted(p.name for p in run.iterdir()) == ["curve.csv.bak", "curve.csv.bak.1"]
    assert (run / "curve.csv.bak").read_text() == "update\n0\n"


# --- unwritable folders --------------------------------------------------------------------


def test_an_unwritable_out_fails_before_compiling(tmp_path, capsys):
    (tmp_path / "file").write_text("not a folder")
    out = tmp_path / "file" / "run"
    assert ppo.main(["--task", "toggle", "--out", str(out), "--steps", "4096"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"error: --out {out} is not writable: Not a directory ({tmp_path / 'file'})"
    ]
    RunFolder(tmp_path / "new" / "run", "[t]").check_writable()
    assert not (tmp_path / "new").exists()  # the check creates nothing


class FakeLlamaPlanner:
    """Stands in for the llama.cpp backend (no model load): records the cache it was handed."""

    name = "fake"
    made: list = []

    def __init__(self, config, cache=None):
        self.cache = cache
        FakeLlamaPlanner.made.append(self)

    def plan(self, text):
        return PlanResult(steps=("go to goal",), raw_text="1. go to goal", path="llm_first_try", latency_s=0.0)


def test_planner_with_an_unwritable_cache_dir_plans_without_the_cache(tmp_path, monkeypatch, capsys):
    import planner.llama

    monkeypatch.setattr(planner.llama, "LlamaCppPlanner", FakeLlamaPlanner)
    (tmp_path / "file").write_text("x")
    cache_dir = tmp_path / "file" / "plans"
    assert planner_cli.main(["--scene-file", str(SCENE), "--cache-dir", str(cache_dir)]) == 0
    captured = capsys.readouterr()
    assert captured.out == "go to goal\n"
    assert captured.err.splitlines() == [f"planner: warning: plan cache off: cannot write {cache_dir}: Not a directory"]
    assert FakeLlamaPlanner.made[-1].cache is None
    assert PlanCache(cache_dir).put("ab" * 32, FakeLlamaPlanner(None).plan("")) is False  # never raises


@pytest.mark.slow
def test_planner_with_stdin_closed_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdin", None)
    assert planner_cli.main(["--scene-file", "-", "--mode", "symbolic"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "planner: error: --scene-file -: stdin is closed; pipe the scene text in or pass a file"
    ]
    # a real closed descriptor 0 (`<&-`): Python starts with sys.stdin None
    proc = subprocess.run(["sh", "-c", 'exec "$0" -m planner --scene-file - --mode symbolic <&-', sys.executable],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        "planner: error: --scene-file -: stdin is closed; pipe the scene text in or pass a file"
    ]


def test_planner_does_not_echo_a_huge_mission_line(monkeypatch, capsys):
    mission = "go to " + "x" * 10_000_000
    monkeypatch.setattr(sys, "stdin", io.StringIO(f"The scene contains:\nOnly one room.\n- robot\n- goal\nMission: {mission}"))
    assert planner_cli.main(["--scene-file", "-", "--mode", "symbolic"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and len(err) < 500 and "(10,000,015 chars)" in err


# --- a real run killed at a random point -----------------------------------------------------

KILL_UPDATES = 10
KILL_ARGS = ["--task", "toggle", "--rooms", "1", "--num-envs", "64", "--num-steps", "8", "--num-minibatches", "2",
             "--pool-size", "128", "--pool-refresh", "16", "--seed", "5", "--steps", str(KILL_UPDATES * 64 * 8),
             "--updates-per-call", "1", "--ckpt-minutes", "0", "--log-seconds", "0", *TINY_NET_FLAGS]  # fmt: skip
TIMED_COLUMNS = {"wall_s", "steps_per_s"}  # the host's timings differ between runs


def ppo_cli(out: Path, *extra: str) -> subprocess.Popen:
    """train/ppo.py in a child process (the session's XLA flags and compile cache are inherited)."""
    return subprocess.Popen([sys.executable, str(ROOT / "train" / "ppo.py"), *KILL_ARGS, "--out", str(out), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip


def complete_steps(run: Path) -> int:
    return sum(1 for p in (run / ckpt.CKPT_DIR).glob("*") if (p / "sha256.json").exists()) if (run / ckpt.CKPT_DIR).exists() else 0


def run_rows(run: Path) -> list[dict]:
    with open(run / "curve.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIMED_COLUMNS} for r in csv.DictReader(f)]


def final_state(run: Path):
    restored = ckpt.load(run)
    return restored.meta["update"], jax.tree.leaves(restored.params)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight") / "run"
    proc = ppo_cli(out)
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log[-2000:]
    return out


@pytest.mark.slow  # the straight run, then per case the victim and its resume (~20 s a child on 2 cores, compile cached)
@pytest.mark.parametrize("kind", ["kill-9", "sigterm-or-sigint"])
def test_a_run_stopped_at_a_random_point_resumes_to_the_straight_runs_end(kind, straight_run, tmp_path):
    """The victim is signalled after a random number of its per-update checkpoints, at a random moment of the
    next update or save (the seed is in the message; SIGTERM or SIGINT drawn too); `--resume` then ends on the
    straight run's parameters and CSV rows, bit for bit. SIGTERM / SIGINT save and exit 143 / 130 (once also
    after a periodic save of the same step); kill -9 leaves at most a torn newest step."""
    seed = random.randrange(2**32)
    rng = random.Random(seed)
    sig = signal.SIGKILL if kind == "kill-9" else rng.choice([signal.SIGTERM, signal.SIGINT])
    after, delay = rng.randint(1, KILL_UPDATES // 2), rng.uniform(0.0, 0.3)
    victim = tmp_path / "victim"
    proc = ppo_cli(victim)
    deadline = time.monotonic() + 300
    while complete_steps(victim) < after and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(delay)
    proc.send_signal(sig)
    log, _ = proc.communicate(timeout=300)
    why = f"seed {seed}: signal {sig.name} after {after} checkpoints + {delay:.2f} s"
    if proc.returncode != 0:  # 0: it finished before the signal landed (a resume then changes nothing)
        assert proc.returncode == {signal.SIGKILL: -9, signal.SIGTERM: 143, signal.SIGINT: 130}[sig], f"{why}\n{log[-3000:]}"
    if sig != signal.SIGKILL and proc.returncode != 0:
        assert "--resume" in log, why  # the stop line says how to go on
    proc = ppo_cli(victim, "--resume")
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, f"{why}\n{log[-2000:]}"
    (u_a, a), (u_b, b) = final_state(straight_run), final_state(victim)
    assert u_a == u_b == KILL_UPDATES, why
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=why)
    assert run_rows(victim) == run_rows(straight_run), why
