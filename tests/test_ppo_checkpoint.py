"""Checkpoints: save/restore round trip (params, optimiser state, config, counters), path
resolution, and clear one-line errors for a bad --task or a missing/corrupt checkpoint."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from train import checkpoint as ckpt
from train import evaluate as ev
from train import ppo
from train.network import NetworkConfig, add_target_channel, init_params, rescale_view, widen_frames
from train.update_loop import _init_params_from

ROOT = Path(__file__).resolve().parent.parent
CFG = ppo.PPOConfig(task="toggle", num_envs=64, num_steps=8, num_minibatches=2)


@pytest.fixture(scope="module")
def state():
    _, params = init_params(jax.random.key(1))
    opt_state = ppo.make_optimizer(CFG).init(params)
    return params, opt_state


def save(directory, state, step=4096, **meta):
    params, opt_state = state
    config = dict(network=CFG.network.to_dict(), ppo=CFG.to_dict())
    return ckpt.save(directory, step, params, config, dict(dict(update=1, key=[0, 1]), **meta), opt_state=opt_state)


def assert_same_tree(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip(tmp_path, state):
    params, opt_state = state
    step_dir = save(tmp_path / "run" / "ckpt", state, wall_s=12.5)
    assert step_dir == (tmp_path / "run" / "ckpt" / "4096").absolute()
    like_p, like_o = ppo.make_update(CFG).abstract_state()
    back = ckpt.load(tmp_path / "run", params_like=like_p, opt_state_like=like_o)
    assert_same_tree(back.params, params)
    assert_same_tree(back.opt_state, opt_state)
    assert back.meta["env_steps"] == 4096 and back.meta["update"] == 1 and back.meta["wall_s"] == 12.5
    assert ppo.PPOConfig.from_dict(back.config["ppo"]) == CFG
    assert NetworkConfig.from_dict(back.config["network"]) == CFG.network
    # without a target the params come back as the same nested dict of arrays
    assert_same_tree(ckpt.load(step_dir).params, params)


def test_export_drops_the_optimiser_state_and_adds_meta(tmp_path, state):
    params, _ = state
    save(tmp_path / "run" / "ckpt", state, wall_s=3.0)
    out = ckpt.export(tmp_path / "run", tmp_path / "shipped", {"command": "python train/ppo.py --task toggle"})
    assert not (out / "opt_state").exists()
    back = ckpt.load(tmp_path / "shipped")
    assert_same_tree(back.params, params)
    assert back.meta["command"].endswith("--task toggle") and back.meta["wall_s"] == 3.0 and back.meta["env_steps"] == 4096
    assert ppo.PPOConfig.from_dict(back.config["ppo"]) == CFG
    with pytest.raises(ckpt.CheckpointError, match="cannot resume"):
        ckpt.load(tmp_path / "shipped", params_like=params, opt_state_like=state[1])
    with pytest.raises(ckpt.CheckpointError, match="already holds"):
        ckpt.export(tmp_path / "run", tmp_path / "shipped")


def test_resolve_run_dir_ckpt_dir_step_dir_and_latest(tmp_path, state):
    run = tmp_path / "run"
    for step in (4096, 8192, 12288, 16384):
        save(run / "ckpt", state, step=step)
    latest = (run / "ckpt" / "16384").absolute()
    assert ckpt.resolve(run).absolute() == latest
    assert ckpt.resolve(run / "ckpt").absolute() == latest
    assert ckpt.resolve(run / "ckpt" / "12288").name == "12288"
    assert sorted(p.name for p in (run / "ckpt").iterdir() if p.name.isdigit()) == ["12288", "16384", "8192"]  # keep 3
    # a step directory copied anywhere under any name still loads
    shutil.copytree(latest, tmp_path / "goto_goal_expert")
    assert ckpt.load(tmp_path / "goto_goal_expert").meta["env_steps"] == 16384


def test_missing_checkpoint_error_names_the_path(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match=f"no checkpoint at {tmp_path / 'nope'}"):
        ckpt.load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ckpt.CheckpointError, match="no step directories"):
        ckpt.load(tmp_path / "empty")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ckpt.CheckpointError, match="is a file"):
        ckpt.load(tmp_path / "file")


def test_incomplete_and_corrupt_checkpoints(tmp_path, state):
    step_dir = save(tmp_path / "a", state)
    shutil.rmtree(step_dir / "meta")
    with pytest.raises(ckpt.CheckpointError, match=f"incomplete checkpoint at {step_dir}: missing meta"):
        ckpt.load(step_dir)

    step_dir = save(tmp_path / "b", state)
    for f in (step_dir / "params").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00garbage" * 7)
    with pytest.raises(ckpt.CheckpointError, match=f"corrupt or unreadable checkpoint at {step_dir}"):
        ckpt.load(step_dir)

    step_dir = save(tmp_path / "c", state)
    (step_dir / "config" / "metadata").write_text("{not json")
    with pytest.raises(ckpt.CheckpointError, match=str(step_dir)):
        ckpt.load(step_dir)


def test_evaluate_cli_errors_are_one_line(tmp_path, state, capsys):
    missing = tmp_path / "missing"
    assert ev.main([str(missing), "--task", "toggle"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: no checkpoint at {missing}: the path does not exist"
    step_dir = save(tmp_path / "b", state)
    for f in (step_dir / "params").rglob("*"):
        if f.is_file():
            f.write_bytes(b"junk")
    assert ev.main([str(step_dir), "--task", "toggle"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: corrupt or unreadable checkpoint at {step_dir}") and "\n" not in err


def test_ppo_cli_resume_and_out_errors(tmp_path, state, capsys):
    assert ppo.main(["--task", "toggle", "--out", str(tmp_path / "fresh"), "--resume"]) == 2
    assert "--resume: no checkpoint under" in capsys.readouterr().err
    save(tmp_path / "used" / "ckpt", state)
    assert ppo.main(["--task", "toggle", "--out", str(tmp_path / "used"), "--steps", "1000"]) == 2
    assert "already holds checkpoints" in capsys.readouterr().err
    assert ppo.main(["--task", "pickup", "--out", str(tmp_path / "used"), "--resume"]) == 2
    assert "is a 'toggle' run, not 'pickup'" in capsys.readouterr().err
    assert ppo.main(["--task", "toggle", "--init-from", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 2
    assert f"no checkpoint at {tmp_path / 'nope'}" in capsys.readouterr().err
    # --resume keeps the saved config: a flag that would change it is refused, one that repeats it is not
    assert ppo.main(["--task", "toggle", "--out", str(tmp_path / "used"), "--resume", "--lr-init", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "these flags would change it: --lr-init 0.1" in err and "only --steps" in err
    cfg = ppo.resumed_config(*ppo.parse_args(["--task", "toggle", "--resume", "--num-envs", "64", "--steps", "99"]),
                             tmp_path / "used")  # fmt: skip
    assert cfg == CFG.replace(total_steps=99)


def test_bad_sizes_are_errors_not_defaults(tmp_path, capsys):
    for flags, message in ((["--steps", "0"], "total_steps must be positive"),
                           (["--num-envs", "-4"], "num_envs must be positive"),
                           (["--start-fraction", "1.5"], "start_fraction must be in (0, 1]")):  # fmt: skip
        assert ppo.main(["--task", "toggle", "--out", str(tmp_path / "x"), *flags]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
@pytest.mark.parametrize("script", ["train/ppo.py", "train/evaluate.py"])
def test_bad_task_is_a_clear_usage_error(script):
    proc = subprocess.run(
        [sys.executable, script, "--task", "fly"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert "invalid choice: 'fly'" in proc.stderr and "goto_goal" in proc.stderr
    assert "Traceback" not in proc.stderr


SAVE_ON_TWO_DEVICES = """
import sys, jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from train import checkpoint as ckpt
from train.network import init_params
assert jax.device_count() == 2
_, params = init_params(jax.random.key(3))
params = jax.device_put(params, NamedSharding(Mesh(np.array(jax.devices()), ("data",)), P()))
ckpt.save(sys.argv[1], 4096, params, dict(network={}, ppo={}), dict(update=1))
"""


@pytest.mark.slow
def test_a_checkpoint_saved_on_two_devices_loads_on_one(tmp_path):
    # training runs data-parallel over 2 host devices; the committed models must load anywhere
    # the session's XLA flags kept (the same compiler settings give the same initial parameters), plus 2 devices
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SAVE_ON_TWO_DEVICES, str(tmp_path / "ckpt")], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert jax.device_count() == 1
    _, params = init_params(jax.random.key(3))
    assert_same_tree(ckpt.load(tmp_path).params, params)  # structure from the checkpoint's metadata
    like = jax.eval_shape(lambda: params)
    assert_same_tree(ckpt.load(tmp_path, params_like=like).params, params)


def test_init_from_a_shorter_frame_stack_widens_it_and_nothing_else(tmp_path, state):
    params, _ = state
    save(tmp_path / "run" / "ckpt", state)
    _, widened = _init_params_from(tmp_path / "run", NetworkConfig(frames=8))
    assert_same_tree(widened, widen_frames(params, 4, 8))
    assert widened["image"]["Conv2x2_0"]["kernel"].shape[2] == 8 * 3
    _, same = _init_params_from(tmp_path / "run", NetworkConfig())
    assert_same_tree(same, params)
    _, scanned = _init_params_from(tmp_path / "run", NetworkConfig(mission_gru="scan"))  # the same parameters
    assert_same_tree(scanned, params)
    # a recurrent core added: zero rows for its output in the heads' first layers, every other parameter as it was
    _, cored = _init_params_from(tmp_path / "run", NetworkConfig(frames=8, core=16))
    kernel = cored["actor"]["Dense_0"]["kernel"]
    assert kernel.shape[0] == params["actor"]["Dense_0"]["kernel"].shape[0] + 16 and not np.asarray(kernel[-16:]).any()
    assert_same_tree({k: v for k, v in cored.items() if k not in ("core", "actor", "critic")},
                     {k: v for k, v in widen_frames(params, 4, 8).items() if k not in ("actor", "critic")})
    assert cored["core"]["w_i"].shape == (NetworkConfig(frames=8).features, 3 * 16)
    with pytest.raises(ckpt.CheckpointError, match="can only be widened"):
        _init_params_from(tmp_path / "run", NetworkConfig(frames=2))
    with pytest.raises(ckpt.CheckpointError, match="differs from this run's$"):
        _init_params_from(tmp_path / "run", NetworkConfig(frames=8, hidden=(32, 32)))
    # another view scale: the first kernel rescaled (and widened), nothing else changed
    _, unit = _init_params_from(tmp_path / "run", NetworkConfig(frames=8, view_scale="unit"))
    assert_same_tree(unit, rescale_view(widen_frames(params, 4, 8), "pixel", "unit"))
    assert_same_tree(unit["actor"], params["actor"])
    _, onehot = _init_params_from(tmp_path / "run", NetworkConfig(frames=8, view_scale="colour-onehot"))
    assert_same_tree(onehot, rescale_view(widen_frames(params, 4, 8), "pixel", "colour-onehot"))
    assert onehot["image"]["Conv2x2_0"]["kernel"].shape[2] == 8 * 8  # (type, 6 colours, state) per frame
    ckpt.save(tmp_path / "onehot" / "ckpt", 1, onehot, dict(network=NetworkConfig(frames=8, view_scale="colour-onehot").to_dict()), {})
    with pytest.raises(ckpt.CheckpointError, match="cannot be converted"):
        _init_params_from(tmp_path / "onehot", NetworkConfig(frames=8))
    # a target channel added: a zero row per frame in the first convolution, after the widening
    _, targeted = _init_params_from(tmp_path / "run", NetworkConfig(frames=8, target_channel=True))
    assert_same_tree(targeted, add_target_channel(widen_frames(params, 4, 8), 8))
    assert targeted["image"]["Conv2x2_0"]["kernel"].shape[2] == 8 * 4
    ckpt.save(tmp_path / "targeted" / "ckpt", 1, targeted, dict(network=NetworkConfig(frames=8, target_channel=True).to_dict()), {})
    with pytest.raises(ckpt.CheckpointError, match="differs from this run's$"):  # a channel is not taken away
        _init_params_from(tmp_path / "targeted", NetworkConfig(frames=8))
    with pytest.raises(ckpt.CheckpointError, match="target channel cannot be converted"):
        _init_params_from(tmp_path / "targeted", NetworkConfig(frames=8, target_channel=True, view_scale="unit"))
