"""train/cli.py: every config field is a flag with its help and default, given flags override the
defaults (aliases, booleans, lists, nested network fields), --resume conflicts are found, and the
one --rooms parser rejects bad input."""

from __future__ import annotations

import argparse
import dataclasses
import json

import pytest

from jaxgrid.missions import KIND_NAMES
from train import cli
from train.distill_config import DistillConfig
from train.network import NetworkConfig
from train.pbt import PBTConfig
from train.ppo_config import PPOConfig


def parser_for(cls, **kwargs):
    p = argparse.ArgumentParser(prog="test", exit_on_error=False)
    return p, cli.add_config_flags(p, cls, **kwargs)


@pytest.mark.parametrize("cls", [PPOConfig, DistillConfig])
def test_every_field_is_a_flag_with_help_and_default(cls):
    p, flags = parser_for(cls)
    paths = {f.path for f in flags}
    for field in dataclasses.fields(cls):
        if dataclasses.is_dataclass(field.default):
            assert all((field.name, sub.name) in paths for sub in dataclasses.fields(field.default))
        else:
            assert (field.name,) in paths
            assert field.metadata.get("help"), f"{cls.__name__}.{field.name} has no help"
    text = p.format_help()
    assert "(default: 20000000)" in text if cls is PPOConfig else "(default: 2000)" in text


def test_no_flags_give_the_defaults_and_given_flags_override():
    p, flags = parser_for(PPOConfig)
    assert cli.config_from_flags(PPOConfig, p.parse_args([]), flags) == PPOConfig()
    args = p.parse_args(["--steps", "1000", "--epochs", "2", "--no-normalize-advantage", "--rooms", "1,2",
                         "--network-hidden", "32,16", "--task", "pickup", "--start-states", "s.npz"])  # fmt: skip
    cfg = cli.config_from_flags(PPOConfig, args, flags)
    assert cfg == PPOConfig(task="pickup", total_steps=1000, num_epochs=2, normalize_advantage=False,
                            room_counts=(1, 2), network=NetworkConfig(hidden=(32, 16)), start_states="s.npz")
    assert cli.given(args, flags)[("network", "hidden")] == (32, 16)


def test_the_trainer_tests_flags_are_their_tiny_network():
    from tiny_nets import TINY_NET, TINY_NET_FLAGS

    p, flags = parser_for(PPOConfig)
    assert cli.config_from_flags(PPOConfig, p.parse_args(TINY_NET_FLAGS), flags).network == TINY_NET


def test_subtasks_reweight_task_alls_mix_and_survive_a_saved_config():
    p, flags = parser_for(PPOConfig)
    cfg = cli.config_from_flags(PPOConfig, p.parse_args(["--task", "all", "--subtasks", "pickup,pickup,toggle"]), flags)
    assert cfg.subtasks == ("pickup", "pickup", "toggle") and cfg.env_params().subtasks == cfg.subtasks
    assert PPOConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # config.json keeps it
    assert PPOConfig(task="all").env_params().subtasks == KIND_NAMES
    with pytest.raises(ValueError, match="task toggle has its own"):
        cli.config_from_flags(PPOConfig, p.parse_args(["--task", "toggle", "--subtasks", "pickup"]), flags)
    with pytest.raises(ValueError, match="unknown subtask kinds"):
        PPOConfig(task="all", subtasks=("pickup", "jump"))


def test_invalid_values_are_the_configs_errors():
    p, flags = parser_for(PPOConfig)
    with pytest.raises(ValueError, match="total_steps must be positive"):
        cli.config_from_flags(PPOConfig, p.parse_args(["--steps", "0"]), flags)
    with pytest.raises(argparse.ArgumentError, match="invalid choice"):
        p.parse_args(["--task", "fly"])


@pytest.mark.parametrize("text, rooms", [("1", (1,)), ("2,3,4", (2, 3, 4))])
def test_rooms_parser(text, rooms):
    assert cli.parse_rooms(text) == rooms


@pytest.mark.parametrize("text", ["", "0", "5", "2,x", "1,,2"])
def test_rooms_parser_rejects(text):
    with pytest.raises(argparse.ArgumentTypeError, match="room counts"):
        cli.parse_rooms(text)


def test_item_flags_convert_and_report_bad_items():
    p, flags = parser_for(DistillConfig)
    cfg = cli.config_from_flags(DistillConfig, p.parse_args(["--kind-weights", "goto_goal=2", "--rounds", "2"]), flags)
    assert cfg.kind_weights == (1.0, 1.0, 1.0, 2.0) and cfg.dagger_rounds == 2
    with pytest.raises(SystemExit):
        p.parse_args(["--kind-weights", "goal=2"])


def test_conflicts_name_the_flags_that_differ_from_a_saved_config():
    p, flags = parser_for(PPOConfig)
    saved = PPOConfig(task="toggle", num_envs=64)
    args = p.parse_args(["--task", "toggle", "--num-envs", "64", "--lr-init", "0.1", "--steps", "5"])
    assert cli.conflicts(args, flags, saved, allowed=("total_steps",)) == ["--lr-init 0.1"]
    nested = p.parse_args(["--network-embed-dim", "8"])
    assert cli.conflicts(nested, flags, saved) == ["--network-embed-dim 8"]


def test_excluded_fields_and_other_defaults():
    p, flags = parser_for(PPOConfig, exclude=("total_steps",), defaults=dict(num_envs=256))
    assert ("total_steps",) not in {f.path for f in flags}
    assert "(default: 256)" in p.format_help()
    p, flags = parser_for(PBTConfig, exclude=("ppo",))
    assert {f.path[0] for f in flags} == {"population", "interval", "replace_fraction", "resample_p", "proposal"}
