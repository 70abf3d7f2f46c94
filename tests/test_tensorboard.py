"""--tensorboard: the CSV rows of a run, also as TensorBoard scalars in `<out>/tb/` (train/run_folder.py).

The event files are read back with tensorboardX's own Event protobuf (TFRecord framing: length, its
CRC, the record, its CRC), so the test needs tensorboardX and not TensorBoard."""

from __future__ import annotations

import csv
import struct
import sys

import pytest
from tiny_nets import TINY_NET_FLAGS

from train import distill, pbt, ppo
from train.run_folder import TB_DIR, TB_MISSING, RunFolder

event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")


def read_scalars(out) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in the event files under out/tb: tag -> [(step, value), ...] in file order."""
    files = sorted((out / TB_DIR).glob("events.out.tfevents.*"))
    assert files, f"no event file in {out / TB_DIR}"
    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in files:
        for event in read_events(path):
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def read_events(path):
    data, pos = path.read_bytes(), 0
    while pos < len(data):
        (length,) = struct.unpack_from("<Q", data, pos)
        yield event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
        pos += 12 + length + 4


def test_csv_rows_become_scalars_at_their_step(tmp_path):
    folder = RunFolder(tmp_path, "[t]", log=lambda s: None, tensorboard=True)
    curve = folder.csv("curve.csv", ("update", "env_steps", "loss", "note"), step="env_steps")
    pop = folder.csv("population.csv", ("update", "agent", "score"), step="update", series="agent")
    curve.write(dict(update=1, env_steps=64, loss=0.5, note=""), dict(update=2, env_steps=128, loss=0.25, note="x"))
    pop.write(dict(update=1, agent=0, score=0.1), dict(update=1, agent=1, score=0.9))
    folder.close()
    scalars = read_scalars(tmp_path)
    assert scalars == {
        "curve/update": [(64, 1.0), (128, 2.0)],
        "curve/loss": [(64, 0.5), (128, 0.25)],  # the text column has no scalar
        "population/agent0/score": [(1, pytest.approx(0.1))],
        "population/agent1/score": [(1, pytest.approx(0.9))],
    }


def test_a_resumed_run_purges_the_events_after_its_checkpoint(tmp_path):
    """TensorBoard drops earlier events at or after a SessionLog START's step: the rows cut_csv drops."""
    first = RunFolder(tmp_path, "[t]", log=lambda s: None, tensorboard=True)
    first.csv("curve.csv", ("env_steps", "loss"), step="env_steps").write(
        dict(env_steps=64, loss=1.0), dict(env_steps=128, loss=2.0))  # fmt: skip
    first.close()
    again = RunFolder(tmp_path, "[t]", log=lambda s: None, tensorboard=True)
    again.cut_csv("curve.csv", "env_steps", 64)  # the checkpoint was at 64 env steps
    again.csv("curve.csv", ("env_steps", "loss"), step="env_steps").write(dict(env_steps=128, loss=3.0))
    again.close()
    files = sorted((tmp_path / TB_DIR).glob("events.out.tfevents.*"))
    assert len(files) == 2
    starts = [e.step for e in read_events(files[1]) if e.HasField("session_log")]
    assert starts == [65]
    assert read_scalars(tmp_path)["curve/loss"] == [(64, 1.0), (128, 2.0), (128, 3.0)]  # what TensorBoard purges


def test_without_the_flag_no_tb_folder(tmp_path):
    folder = RunFolder(tmp_path, "[t]", log=lambda s: None)
    folder.csv("curve.csv", ("env_steps", "loss")).write(dict(env_steps=1, loss=0.0))
    folder.close()
    assert not (tmp_path / TB_DIR).exists()


TINY_FLAGS = ["--task", "goto_goal", "--rooms", "1", "--steps", "256", "--num-envs", "16", "--num-steps", "8",
              "--num-minibatches", "2", "--epochs", "1", "--pool-size", "32", "--pool-refresh", "16",
              "--log-seconds", "0", "--tensorboard", *TINY_NET_FLAGS]  # fmt: skip


@pytest.mark.parametrize("trainer, argv", [
    (ppo.main, TINY_FLAGS),
    (distill.main, ["--tensorboard"]),
    (pbt.main, ["--task", "goto_goal", "--population", "2", "--tensorboard"]),
])  # fmt: skip
def test_missing_tensorboardx_is_one_line_and_exit_2(trainer, argv, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # `import tensorboardX` now raises ImportError
    assert trainer(argv + ["--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {TB_MISSING}"
    assert not (tmp_path / "run").exists()  # refused before any work


@pytest.mark.slow
def test_ppo_run_writes_the_csv_scalars(tmp_path):
    out = tmp_path / "run"
    assert ppo.main(TINY_FLAGS + ["--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "curve.csv", newline="")))
    assert len(rows) == 2
    scalars = read_scalars(out)
    assert set(scalars) == {f"curve/{name}" for name in rows[0] if name != "env_steps"}
    for name in ("mean_return", "total_loss", "lr"):
        steps_values = scalars[f"curve/{name}"]
        assert [s for s, _ in steps_values] == [int(r["env_steps"]) for r in rows]
        assert [v for _, v in steps_values] == pytest.approx([float(r[name]) for r in rows], rel=1e-6)
