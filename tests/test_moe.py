"""The mixture-of-experts executor (train/moe.py): the committed gate routes every mission to its
kind, the MoE acts as the chosen expert, and the trainer learns the routing from reset missions."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.missions import KIND_NAMES, MISSION_KIND, MISSION_TOKENS, MISSIONS
from train import checkpoint as ckpt
from train import moe
from train.evaluate import eval_layouts
from train.executors import load_executor, load_model, model_policy

ROOT = Path(__file__).resolve().parent.parent
COMMITTED = ROOT / "checkpoints" / "moe"


@pytest.fixture(scope="module")
def committed():
    restored = ckpt.load(COMMITTED)
    return restored, moe.GateConfig(**restored.config["moe"]["gate"])


def test_committed_gate_routes_every_mission_to_its_kind(committed):
    restored, gate_config = committed
    routes = np.asarray(moe.gate_routes(gate_config, restored.params))
    wrong = [(MISSIONS[i], KIND_NAMES[r]) for i, r in enumerate(routes) if r != MISSION_KIND[i]]
    assert len(routes) == len(MISSIONS) == 55 and not wrong, wrong


@pytest.fixture(scope="module")
def mid_episode():
    """64 fresh `all` worlds, the first frame pushed three times (a full frame stack, no step compiled)."""
    states, obs = eval_layouts(jaxgrid.params_for_task("all"), jax.random.split(jax.random.key(5), 64))
    stacked = jax.vmap(W.stack_first)(obs)
    for _ in range(3):
        stacked = jax.vmap(W.stack_push)(stacked, obs)
    return states, stacked


@pytest.mark.slow
def test_route_by_mission_id_equals_the_gate_on_the_env_tokens(committed, mid_episode):
    """The policy's table lookup is the gate run on each env's own mission tokens."""
    restored, gate_config = committed
    _, obs = mid_episode
    assert obs.image[:, 0].any()  # the stack is full
    on_tokens = jnp.argmax(moe.Gate(gate_config).apply({"params": restored.params}, obs.mission), -1)
    np.testing.assert_array_equal(on_tokens, moe.gate_routes(gate_config, restored.params)[obs.mission_id])
    np.testing.assert_array_equal(np.asarray(obs.mission), MISSION_TOKENS[np.asarray(obs.mission_id)])


@pytest.mark.slow
def test_moe_action_equals_the_chosen_experts_action(mid_episode):
    executor, meta = load_executor("moe", COMMITTED)
    assert meta["trained_task"] == "all" and len(meta["experts"]) == 4
    states, stacked = mid_episode
    got = np.asarray(jax.jit(executor.policy)(executor.params, states, stacked, jax.random.key(0)))
    kinds = MISSION_KIND[np.asarray(stacked.mission_id)]
    assert set(kinds) == set(range(4))  # every expert is exercised
    experts = [load_model(path)[:2] for path in meta["experts"]]
    model = experts[0][0]  # the experts share one network config (one compile below)
    act = jax.jit(lambda p, s, o: model_policy(model.config)((p, model.apply({"params": p}, method=type(model).mission_table)), s, o, None))
    for k, (_, params) in enumerate(experts):
        want = np.asarray(act(params, states, stacked))
        np.testing.assert_array_equal(got[kinds == k], want[kinds == k], err_msg=KIND_NAMES[k])


def test_a_moe_checkpoint_is_not_a_single_network():
    with pytest.raises(ckpt.CheckpointError, match="mixture-of-experts"):
        load_model(COMMITTED)


@pytest.mark.slow
def test_trainer_learns_the_routing_and_saves_a_loadable_executor(tmp_path):
    cfg = moe.MoEConfig(missions_per_kind=64, heldout_per_kind=32, epochs=60, batch_size=64, seed=1)
    summary = moe.train(cfg, dict(moe.DEFAULT_EXPERTS), tmp_path / "run", log=lambda s: None)
    assert summary["all_missions_accuracy"] == 1.0 and summary["heldout_accuracy"] == 1.0
    assert summary["final_loss"] < 0.05
    restored = ckpt.load(tmp_path / "run")
    assert restored.config["moe"]["experts"] == moe.DEFAULT_EXPERTS
    assert (tmp_path / "run" / "curve.csv").read_text().count("\n") == cfg.epochs + 1
    routes = moe.gate_routes(moe.GateConfig(), restored.params)
    np.testing.assert_array_equal(routes, MISSION_KIND)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--experts", "pickup"], "KIND=CKPT"),
        (["--experts", "jump=checkpoints/all"], "unknown subtask kind"),
        (["--experts", "pickup=/no/such/ckpt"], "expert pickup: no checkpoint"),
        (["--epochs", "0"], "epochs must be positive"),
        (["--batch-size", "100000"], "exceeds"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    assert moe.main(argv + ["--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_cli_refuses_an_out_folder_that_holds_a_checkpoint(capsys):
    assert moe.main(["--out", str(COMMITTED)]) == 2
    assert "already holds checkpoints" in capsys.readouterr().err
