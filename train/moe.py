"""The original's mixture-of-experts executor (SPEC Part B 5.4): a learned mission gate that
routes every env, hard, to one of four frozen PPO experts.

    python train/moe.py                                   # -> runs/moe (a few minutes on 2 cores)
    python train/moe.py --out checkpoints/moe --experts pickup=checkpoints/pickup
    python train/evaluate.py runs/moe --task all          # like any other executor

Gate (as the original's): embedding 32 -> 32, GRU 32 -> 128, linear 128 -> 4 over the 32
mission tokens of the newest frame, trained with cross-entropy (Adam, lr 3e-3, 2000 epochs of
batch 512) on the missions of 1000 fresh resets of each subtask kind; the route is its argmax. The
trainer prints the gate's accuracy on the missions of held-out resets and on all 55 missions.

Experts: frozen checkpoints, one per subtask kind, stacked on a kind axis (they share one
network config). The default is the best committed checkpoint of each kind on its own task
(checkpoints/README.md): `goto_goal` and `goto_object` from scratch, `pickup_ft` and
`toggle_ft` fine-tuned from `all`. The jitted policy runs the four experts on every env (one
forward vmapped over the kind axis, four networks' work) and each env takes its routed expert's
greedy action. A mission's tokens are a function of its id, so the policy runs the gate once
per call on the 55 mission strings and each env looks its route up by `mission_id`: the route
the gate gives the env's own tokens (tested), without a 32-step GRU per env step.

The checkpoint holds the gate's parameters; its config names the experts' checkpoints
(references, not copies), resolved from the working directory or else the repository root.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python train/moe.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxgrid
from jaxgrid.missions import KIND_NAMES, MISSION_KIND, MISSION_TOKENS, VOCAB_SIZE
from train import checkpoint as ckpt
from train import cli, curves
from train.distill_data import Teachers, actor_logits, load_teachers, mission_table
from train.evaluate import eval_layouts
from train.executors import Executor
from train.network import ActorCritic, NetworkConfig
from train.run_folder import EXIT_USAGE, RunFolder

ROOT = Path(__file__).resolve().parent.parent
NUM_KINDS = len(KIND_NAMES)
# the best committed checkpoint of each kind on its own task (checkpoints/README.md)
DEFAULT_EXPERTS = {
    "goto_object": "checkpoints/goto_object",
    "toggle": "checkpoints/toggle_ft",
    "pickup": "checkpoints/pickup_ft",
    "goto_goal": "checkpoints/goto_goal",
}


@dataclasses.dataclass(frozen=True)
class GateConfig:
    """The gate's shape (SPEC Part B 5.4)."""

    vocab_size: int = VOCAB_SIZE
    embed_dim: int = 32
    gru_features: int = 128
    num_kinds: int = NUM_KINDS


@dataclasses.dataclass(frozen=True)
class MoEConfig:
    """One gate training run (the original's settings)."""

    missions_per_kind: int = cli.config_field(1000, "training missions per subtask kind, each from a fresh reset")
    heldout_per_kind: int = cli.config_field(1000, "held-out missions per kind (resets with other keys) for the printed accuracy")
    epochs: int = cli.config_field(2000, "epochs over the training missions")
    batch_size: int = cli.config_field(512, "minibatch size (each epoch drops the remainder of a fresh shuffle)")
    lr: float = cli.config_field(3e-3, "Adam learning rate")
    seed: int = cli.config_field(42, "reset keys and init seed")

    def __post_init__(self):
        for name in ("missions_per_kind", "heldout_per_kind", "epochs", "batch_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.batch_size > self.missions_per_kind * NUM_KINDS:
            raise ValueError(f"batch_size {self.batch_size} exceeds the {self.missions_per_kind * NUM_KINDS} training missions")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


class Gate(nn.Module):
    """(B, 32) mission tokens -> (B, num_kinds) logits."""

    config: GateConfig

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        c = self.config
        x = nn.Embed(c.vocab_size, c.embed_dim)(tokens)
        h = nn.RNN(nn.GRUCell(c.gru_features))(x)
        return nn.Dense(c.num_kinds)(h[:, -1])


# --- the gate's data and training ---------------------------------------------------------


RESET_CHUNK = 1000  # resets per call: one compiled program, the shape train/evaluate.py's 1000-episode runs use


def reset_missions(key: jax.Array, per_kind: int) -> tuple[np.ndarray, np.ndarray]:
    """The mission tokens (4 * per_kind, 32) of the first `per_kind` fresh resets of each
    subtask kind in the `all` world (each reset draws its kind uniformly), and their kind
    labels. One compiled reset serves every kind and size."""
    env_params = jaxgrid.params_for_task("all")
    tokens, kinds, chunk = [], [], 0
    while chunk == 0 or min(np.bincount(np.concatenate(kinds), minlength=NUM_KINDS)) < per_kind:
        _, obs = eval_layouts(env_params, jax.random.split(jax.random.fold_in(key, chunk), RESET_CHUNK))
        tokens.append(np.asarray(obs.mission))
        kinds.append(MISSION_KIND[np.asarray(obs.mission_id)])
        chunk += 1
    tokens, kinds = np.concatenate(tokens), np.concatenate(kinds)
    rows = np.concatenate([np.flatnonzero(kinds == k)[:per_kind] for k in range(NUM_KINDS)])
    return tokens[rows], kinds[rows].astype(np.int32)


def gate_accuracy(gate: Gate, params, tokens, labels) -> float:
    return float(np.mean(np.asarray(jnp.argmax(gate.apply({"params": params}, jnp.asarray(tokens)), -1)) == labels))


@functools.lru_cache(maxsize=None)
def _train_fn(gate_config: GateConfig, cfg: MoEConfig):
    """Jitted (params, key, distinct missions (U, 32), sample rows into them (N,), labels (N,))
    -> (params, per-epoch loss (epochs,), per-epoch accuracy).

    A minibatch runs the GRU on the U distinct mission strings (at most 55) and gathers each
    sample's logits by row: the same loss and gradient as running it on the batch's 512 copies
    (the gather's backward sums them), at a tenth of the work."""
    gate = Gate(gate_config)
    opt = optax.adam(cfg.lr)

    def loss_fn(params, distinct, rows, labels):
        logits = gate.apply({"params": params}, distinct)[rows]
        loss = optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
        return loss, jnp.mean(jnp.argmax(logits, -1) == labels)

    @jax.jit
    def run(params, key, distinct, rows, labels):
        n_batches = rows.shape[0] // cfg.batch_size

        def batch_step(carry, batch):
            params, opt_state = carry
            (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, distinct, *batch)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (loss, acc)

        def epoch(carry, epoch_key):
            order = jax.random.permutation(epoch_key, rows.shape[0])[: n_batches * cfg.batch_size]
            order = order.reshape(n_batches, cfg.batch_size)
            carry, (loss, acc) = jax.lax.scan(batch_step, carry, (rows[order], labels[order]))
            return carry, (loss.mean(), acc.mean())

        (params, _), (loss, acc) = jax.lax.scan(epoch, (params, opt.init(params)), jax.random.split(key, cfg.epochs))
        return params, loss, acc

    return run


def train_gate(cfg: MoEConfig, gate_config: GateConfig = GateConfig(), log=print) -> tuple[dict, dict]:
    """Train the gate -> (params, summary with the loss curve and the held-out accuracies)."""
    key = jax.random.key(cfg.seed)
    k_data, k_heldout, k_init, k_train = jax.random.split(key, 4)
    tokens, labels = reset_missions(k_data, cfg.missions_per_kind)
    gate = Gate(gate_config)
    params = gate.init(k_init, jnp.zeros((1, MISSION_TOKENS.shape[1]), jnp.int32))["params"]
    t0 = time.perf_counter()
    distinct, rows = np.unique(tokens, axis=0, return_inverse=True)
    params, loss, acc = _train_fn(gate_config, cfg)(params, k_train, jnp.asarray(distinct), jnp.asarray(rows.reshape(-1)),
                                                    jnp.asarray(labels))  # fmt: skip
    loss, acc = np.asarray(loss), np.asarray(acc)
    wall = time.perf_counter() - t0
    held_tokens, held_labels = reset_missions(k_heldout, cfg.heldout_per_kind)
    summary = dict(
        train_s=round(wall, 1), final_loss=float(loss[-1]), train_accuracy=float(acc[-1]),
        heldout_accuracy=gate_accuracy(gate, params, held_tokens, held_labels),
        all_missions_accuracy=gate_accuracy(gate, params, MISSION_TOKENS, MISSION_KIND),
        distinct_training_missions=len(distinct), loss=loss, accuracy=acc,
    )  # fmt: skip
    log(f"[moe] gate: {cfg.epochs} epochs in {wall:.0f} s (compile included), final loss {loss[-1]:.2e}, "
        f"held-out accuracy {summary['heldout_accuracy']:.4f} ({cfg.heldout_per_kind * NUM_KINDS} reset missions), "
        f"all 55 missions {summary['all_missions_accuracy']:.4f}")  # fmt: skip
    return params, summary


# --- the executor --------------------------------------------------------------------------


def gate_routes(gate_config: GateConfig, gate_params) -> jax.Array:
    """(55,) the expert (kind index) the gate picks for each mission id."""
    return jnp.argmax(Gate(gate_config).apply({"params": gate_params}, jnp.asarray(MISSION_TOKENS)), -1).astype(jnp.int32)


@functools.lru_cache(maxsize=None)
def moe_policy(gate_config: GateConfig, network: NetworkConfig):
    """Greedy actions of the routed expert; policy_params = (gate params, expert params
    (kind, ...), expert mission tables (kind, 55, 128))."""
    model = ActorCritic(network)

    def act(policy_params, state, obs, key):
        gate_params, expert_params, tables = policy_params
        route = gate_routes(gate_config, gate_params)[obs.mission_id]  # (E,)
        logits = jax.vmap(lambda p, t: actor_logits(model, p, obs, t))(expert_params, tables)  # (kind, E, 7)
        chosen = jnp.take_along_axis(logits, route[None, :, None], axis=0)[0]
        return jnp.argmax(chosen, axis=-1).astype(jnp.int32)

    return act


def resolve_expert(path: str) -> str:
    """A stored expert reference -> a path that exists: as given (absolute or from the working
    directory), else relative to the repository root (so `checkpoints/NAME` works from anywhere)."""
    p = Path(path)
    return str(p if p.is_absolute() or p.exists() else ROOT / p)


def load_experts(paths: dict[str, str]) -> Teachers:
    return load_teachers({kind: resolve_expert(p) for kind, p in paths.items()}, role="expert")


def moe_executor(name: str, gate_config: GateConfig, gate_params, experts: Teachers) -> Executor:
    tables = jax.jit(jax.vmap(functools.partial(mission_table, ActorCritic(experts.network))))(experts.params)
    return Executor(name, moe_policy(gate_config, experts.network), (gate_params, experts.params, tables),
                    experts.network.frames)  # fmt: skip


def load_moe_executor(name: str, restored: ckpt.Checkpoint) -> tuple[Executor, dict]:
    """The executor of a MoE checkpoint (already read by `ckpt.load`) and its metadata."""
    moe = restored.config["moe"]
    try:
        gate_config = GateConfig(**moe["gate"])
        paths = dict(moe["experts"])
    except (KeyError, TypeError) as e:
        raise ckpt.CheckpointError(f"checkpoint at {restored.path} has an unreadable moe config: {e}") from None
    experts = load_experts(paths)
    meta = dict(checkpoint=str(restored.path), trained_env_steps=restored.meta.get("env_steps"),
                trained_task=ckpt.trained_task(restored.config), experts=list(experts.paths))  # fmt: skip
    return moe_executor(name, gate_config, restored.params, experts), meta


# --- the run --------------------------------------------------------------------------------


def train(cfg: MoEConfig, expert_paths: dict[str, str], out: str, command: str = "", log=print) -> dict:
    """Refuse an --out that holds a checkpoint, load the experts (a bad path fails before any
    training), train the gate, save -> summary."""
    folder = RunFolder(out, "moe", log=log)
    folder.start_fresh(csv_names=("curve.csv",))
    experts = load_experts(expert_paths)
    folder.write_config(dict(moe=dataclasses.asdict(cfg), experts=expert_paths))
    gate_config = GateConfig()
    params, summary = train_gate(cfg, gate_config, log=log)
    loss, acc = summary.pop("loss"), summary.pop("accuracy")
    log_csv = folder.csv("curve.csv", ("epoch", "loss", "train_accuracy"))
    log_csv.write(*(dict(epoch=e + 1, loss=f"{loss[e]:.6g}", train_accuracy=f"{acc[e]:.6g}") for e in range(len(loss))))
    folder.close()
    _plot(loss, acc, Path(out) / "curve.png")
    # each expert's whole training (its checkpoint's total over chained runs, where recorded)
    expert_steps = [int((m := ckpt.load(p).meta).get("total_env_steps", m["env_steps"])) for p in experts.paths]
    config = dict(network=experts.network.to_dict(), task="all",
                  moe=dict(gate=dataclasses.asdict(gate_config), experts=expert_paths, train=dataclasses.asdict(cfg)))  # fmt: skip
    meta = dict(env_steps=0, total_env_steps=sum(expert_steps), wall_s=summary["train_s"], command=command,
                expert_step_dirs=[str(Path(p).resolve().relative_to(ROOT)) if Path(p).resolve().is_relative_to(ROOT) else str(p)
                                  for p in experts.paths],
                **{k: v for k, v in summary.items() if k.endswith("accuracy")})  # fmt: skip
    saved = ckpt.save(Path(out) / ckpt.CKPT_DIR, 0, params, config, meta, max_to_keep=1)
    log(f"[moe] checkpoint {saved} (experts: {', '.join(f'{k}={v}' for k, v in expert_paths.items())})")
    return dict(summary, checkpoint=str(saved), experts=expert_paths)


def _plot(loss, acc, path: Path):
    fig, axes = curves.new_figure(2, (9, 3.2))
    epochs = np.arange(1, len(loss) + 1)
    axes[0].semilogy(epochs, loss, label="gate cross-entropy")
    axes[1].plot(epochs, acc, label="gate training accuracy")
    curves.finish_axes(axes, "epoch")
    curves.save_png(fig, path)


def parse_experts(items: list[str] | None) -> dict[str, str]:
    """["pickup=PATH", ...] over `DEFAULT_EXPERTS`; ValueError on a malformed or unknown item."""
    paths = dict(DEFAULT_EXPERTS)
    for item in items or []:
        kind, sep, path = item.partition("=")
        if not sep or not path:
            raise ValueError(f"--experts expects KIND=CKPT items, got {item!r}")
        if kind not in paths:
            raise ValueError(f"unknown subtask kind {kind!r} in --experts; expected one of {', '.join(KIND_NAMES)}")
        paths[kind] = path
    return paths


def main(argv=None) -> int:
    """Exit codes: 0 done, 2 bad input (a flag, a missing or unreadable expert, an --out that holds a checkpoint)."""
    p = argparse.ArgumentParser(prog="train/moe.py", description=__doc__.split("\n\n")[0])
    flags = cli.add_config_flags(p, MoEConfig, title="gate training (MoEConfig)")
    p.add_argument("--experts", nargs="+", metavar="KIND=CKPT",
                   help=f"expert checkpoints by subtask kind (default: {' '.join(f'{k}={v}' for k, v in DEFAULT_EXPERTS.items())})")
    p.add_argument("--out", default="runs/moe", help="run directory (default: runs/moe)")
    p.add_argument("--json", metavar="PATH", help="write the summary (accuracies, timings) as JSON")
    args = p.parse_args(argv)
    command = "python train/moe.py " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        cfg = cli.config_from_flags(MoEConfig, args, flags)
        summary = train(cfg, parse_experts(args.experts), args.out, command=command.strip())
    except (ckpt.CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
