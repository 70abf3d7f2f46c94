"""benchmarks/ppo_ab.py: loading the PPO modules from a git ref (before and after the split of
train/ppo.py), and its errors (the timing itself is a script)."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

from benchmarks import ppo_ab
from train import network, ppo, ppo_update

ROOT = pathlib.Path(__file__).resolve().parents[1]
IN_GIT = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode == 0
BEFORE_SPLIT = "e869bde"  # the last commit with train/ppo.py as one module
HAS_BEFORE_SPLIT = IN_GIT and subprocess.run(
    ["git", "cat-file", "-e", f"{BEFORE_SPLIT}:train/ppo.py"], cwd=ROOT, capture_output=True
).returncode == 0


@pytest.mark.skipif(not IN_GIT, reason="needs a git checkout")
def test_ppo_at_a_ref_is_its_own_module():
    assert ppo_ab.ref_files("HEAD") == ppo_ab.PPO_MODULES
    old = ppo_ab.load_at("HEAD")
    assert old is not ppo and old.__name__ == "train_ppo_at_HEAD"
    assert old.make_update is not ppo.make_update  # its own cache, so both versions compile
    assert old.make_update.__module__ == "train_ppo_update_at_HEAD"  # the ref's update, not the working tree's
    assert old.PPOConfig(task="toggle").task == "toggle"
    assert sys.modules["train.ppo_update"] is ppo_update  # the working tree's again for everyone else


@pytest.mark.skipif(not HAS_BEFORE_SPLIT, reason="needs the git history before the split")
def test_a_ref_before_the_split_loads_its_one_module():
    assert ppo_ab.ref_files(BEFORE_SPLIT) == ("train/ppo.py",)
    old = ppo_ab.load_at(BEFORE_SPLIT)
    assert old.make_update.__module__ == f"train_ppo_at_{BEFORE_SPLIT}"
    assert old.ActorCritic is network.ActorCritic  # only ppo.py comes from the ref


@pytest.mark.skipif(not IN_GIT, reason="needs a git checkout")
def test_the_refs_network_is_what_its_ppo_imports():
    old = ppo_ab.load_at("HEAD", ("train/network.py", *ppo_ab.PPO_MODULES))
    assert sys.modules["train_ppo_update_at_HEAD"].ActorCritic.__module__ == "train_network_at_HEAD"
    assert sys.modules["train_ppo_update_at_HEAD"].ActorCritic is not network.ActorCritic
    assert old.make_update.__module__ == "train_ppo_update_at_HEAD"
    assert sys.modules["train.network"] is network


def test_unknown_ref_is_a_clear_error(capsys):
    assert ppo_ab.main(["--baseline", "no-such-ref-1f2e", "--devices", "1"]) == 2
    err = capsys.readouterr().err
    assert "no-such-ref-1f2e" in err and "train/ppo.py" in err


def test_files_must_end_with_ppo(capsys):
    assert ppo_ab.main(["--baseline", "HEAD", "--devices", "1", "--files", "train/ppo.py", "train/network.py"]) == 2
    assert "must end with train/ppo.py" in capsys.readouterr().err
