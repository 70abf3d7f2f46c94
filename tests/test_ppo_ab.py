"""benchmarks/ppo_ab.py: loading train/ppo.py (and the modules it imports) from a git ref, and its errors
(the timing itself is a script)."""

from __future__ import annotations

import importlib.util
import pathlib
import subprocess

import pytest

from train import network, ppo

ROOT = pathlib.Path(__file__).resolve().parents[1]
# benchmarks/ is a folder of scripts, not a package: load the script by path
_spec = importlib.util.spec_from_file_location("ppo_ab", ROOT / "benchmarks" / "ppo_ab.py")
ppo_ab = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ppo_ab)

IN_GIT = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode == 0


@pytest.mark.skipif(not IN_GIT, reason="needs a git checkout")
def test_ppo_at_a_ref_is_its_own_module():
    old = ppo_ab.load_at("HEAD")
    assert old is not ppo and old.__name__ == "train_ppo_at_HEAD"
    assert old.make_update is not ppo.make_update  # its own cache, so both versions compile
    assert old.PPOConfig(task="toggle").task == "toggle"
    assert old.ActorCritic is network.ActorCritic  # by default only ppo.py comes from the ref


@pytest.mark.skipif(not IN_GIT, reason="needs a git checkout")
def test_the_refs_network_is_what_its_ppo_imports():
    import sys

    old = ppo_ab.load_at("HEAD", ("train/network.py", "train/ppo.py"))
    assert old.ActorCritic is not network.ActorCritic
    assert old.ActorCritic.__module__ == "train_network_at_HEAD"
    assert sys.modules["train.network"] is network  # the working tree's again for everyone else


def test_unknown_ref_is_a_clear_error(capsys):
    assert ppo_ab.main(["--baseline", "no-such-ref-1f2e", "--devices", "1"]) == 2
    err = capsys.readouterr().err
    assert "no-such-ref-1f2e" in err and "train/ppo.py" in err


def test_files_must_end_with_ppo(capsys):
    assert ppo_ab.main(["--baseline", "HEAD", "--devices", "1", "--files", "train/ppo.py", "train/network.py"]) == 2
    assert "must end with train/ppo.py" in capsys.readouterr().err
