"""LoRA fine-tuning of the planner's GGUF model on (scene text -> shortest plan), in JAX.

    python train/finetune_planner.py --out runs/planner-lora              # the embedded SmolLM2-135M
    python train/finetune_planner.py --out runs/planner-lora --resume     # continue a stopped run
    python train/finetune_planner.py --out runs/x --examples 64 --steps 4 # a smoke run

Data (train/planner_data.py): generated complex scenes labelled by the symbolic planner, none of
them a paper scene or one of benchmarks/planner.py's generated set (seed 0).

Model: the GGUF base read and dequantised by planner/gguf_model.py, frozen; LoRA on the
`lora_targets` linears of the upper `lora_layers` blocks. The blocks below carry no adapter,
so they run without gradient. Prompt: `planner.prompt.compact_messages`, rendered and tokenized
by `planner.llama.chat_tokens` (llama.cpp's tokenizer), exactly what the backend sends when the
adapter is loaded; the loss is the cross-entropy of the plan's tokens and the end-of-turn
token only. Sequences are padded to multiples of 32 (prompt + answer) and 16 (answer), so the
jitted step compiles a handful of times.

Held-out eval every `eval_every` steps: teacher-forced exact match on scenes from other seeds,
which equals greedy decoding's exact match (greedy writes the reference iff every reference
token is the argmax after the ones before it); split into one-step and multi-step scenes.
Output: `<out>/adapter.gguf` (a GGUF LoRA adapter for `Llama(lora_path=...)`, f16), written
at every checkpoint and at the end, plus the run folder of train/run_folder.py (config.json,
curve.csv, eval.csv, curve.png, ckpt/).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python train/finetune_planner.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np
import optax

from train import checkpoint as ckpt
from train import cli, curves
from train.planner_data import (BENCHMARK_SEED, Encoded, encode, epoch_batches, excluded_texts, labelled_scenes,
                                length_sorted, pad_batch)
from train.run_folder import EXIT_DIVERGED, EXIT_USAGE, HostLoop, RunFolder, TrainingDiverged

TAG = "[finetune]"
ADAPTER_FILE = "adapter.gguf"


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """One fine-tuning run."""

    base: str = cli.config_field("smollm2", "base GGUF model: a path, or smollm2 for the embedded model")
    examples: int = cli.config_field(2600, "training examples (distinct scenes)")
    epochs: int = cli.config_field(2, "passes over the training examples")
    heldout: int = cli.config_field(160, "held-out scenes for the periodic eval (other seeds)")
    one_step_share: float = cli.config_field(0.3, "share of one-step plans among the training and held-out scenes")
    all_kinds_share: float = cli.config_field(0.35, "share of scenes whose mission is any subtask (the rest: go to goal)")
    main_share: float = cli.config_field(0.0, "share of the go-to-goal scenes drawn from the main job's world (2-4 rooms, "
                                         "no decoy doors; the rest: 1-4 rooms with decoys)")
    main_rooms: str = cli.config_field("2,3,4", "room counts of the main job's world's scenes, comma-separated (the "
                                       "main job draws 2-4; fewer to train on the harder layouts)")
    main_p_locked: float = cli.config_field(0.5, "probability that a door of the main job's world's scenes is locked "
                                            "(the main job's: 0.5; higher draws more chains of locked doors)")
    clutter_share: float = cli.config_field(0.0, "share of the go-to-goal scenes given 1-3 distractor objects (balls, and "
                                            "keys and boxes of colours no door has; planner_data.with_clutter)")
    long_share: float = cli.config_field(0.0, "share of the main job's world's multi-step scenes whose plans have 5 or "
                                         "more steps (the generator makes ~2%; planner_data.LONG_PLAN)")
    batch_size: int = cli.config_field(8, "examples per step")
    lr: float = cli.config_field(1e-3, "AdamW peak learning rate (linear warm-up, cosine decay to 10%)")
    warmup_steps: int = cli.config_field(20, "linear warm-up steps")
    weight_decay: float = cli.config_field(0.0, "AdamW weight decay on the LoRA parameters")
    lora_rank: int = cli.config_field(16, "LoRA rank")
    lora_alpha: float = cli.config_field(32.0, "LoRA alpha (the update is scaled by alpha / rank)")
    lora_layers: int = cli.config_field(10, "LoRA on the upper N blocks (the blocks below run without gradient)")
    lora_targets: str = cli.config_field("q,k,v,o,gate,up,down", "the linears that get adapters, comma-separated")
    eval_every: int = cli.config_field(50, "held-out eval every N steps")
    init_adapter: str = cli.config_field("", "start the LoRA from this GGUF adapter ('default': the committed one) "
                                         "instead of B = 0; its rank, alpha and targets must be this run's, its "
                                         "blocks the upper ones of --lora-layers (added blocks start at B = 0)")
    seed: int = cli.config_field(1, "scene and initialisation seed (the held-out scenes use seed + 1000)")
    answer_format: str = cli.config_field("plan", "what the model learns to write: 'plan', or 'reach' (the rooms the "
                                          "robot can walk to, then the plan; planner/reach.py); stored in the adapter")
    scene_format: str = cli.config_field("text", "how the prompt writes the scene: 'text' (as given), or 'doors_by_room' "
                                         "(each door listed in both rooms it joins; planner/prompt.py); stored in the adapter")

    def __post_init__(self):
        for name in ("examples", "epochs", "heldout", "batch_size", "lora_rank", "lora_layers", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("one_step_share", "all_kinds_share", "main_share", "main_p_locked", "clutter_share", "long_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        self.main_room_counts  # validates the room counts
        if not self.lr > 0 or self.warmup_steps < 0 or self.weight_decay < 0:
            raise ValueError("lr must be positive, warmup_steps and weight_decay non-negative")
        if self.seed == BENCHMARK_SEED or self.seed + 1000 == BENCHMARK_SEED:
            raise ValueError(f"seed {BENCHMARK_SEED} is benchmarks/planner.py's held-out set; choose another")
        self.lora_spec()  # validates the targets
        from planner.reach import ANSWER_FORMATS

        if self.answer_format not in ANSWER_FORMATS:
            raise ValueError(f"answer_format must be one of {ANSWER_FORMATS}, got {self.answer_format!r}")
        from planner.prompt import SCENE_FORMATS

        if self.scene_format not in SCENE_FORMATS:
            raise ValueError(f"scene_format must be one of {SCENE_FORMATS}, got {self.scene_format!r}")

    @property
    def main_room_counts(self) -> tuple[int, ...]:
        try:
            counts = tuple(int(n) for n in self.main_rooms.split(","))
        except ValueError:
            counts = ()
        if not counts or len(set(counts)) != len(counts) or not set(counts) <= {2, 3, 4}:
            raise ValueError(f"main_rooms must be distinct room counts of 2, 3 and 4, comma-separated; got {self.main_rooms!r}")
        return counts

    @property
    def steps(self) -> int:
        return self.epochs * math.ceil(self.examples / self.batch_size)

    def lr_schedule(self):
        """Linear warm-up to `lr`, cosine decay to 10% of it at the last step."""
        return optax.warmup_cosine_decay_schedule(0.0, self.lr, max(self.warmup_steps, 1),
                                                  max(self.steps, self.warmup_steps + 1), self.lr * 0.1)  # fmt: skip

    def lora_spec(self):
        from planner.gguf_model import LoraSpec

        targets = tuple(t.strip() for t in self.lora_targets.split(",") if t.strip())
        return LoraSpec(rank=self.lora_rank, alpha=self.lora_alpha, n_layers=self.lora_layers, targets=targets)


# --- the model's jitted pieces ------------------------------------------------------------


def make_functions(hp, spec, cfg: FinetuneConfig):
    """(optimizer, train_step, eval_batch): the jitted core. The frozen weights are arguments, not constants."""
    from planner import gguf_model as gm

    start = gm.lora_start(hp, spec)
    scale = spec.alpha / spec.rank
    optimizer = optax.adamw(cfg.lr_schedule(), weight_decay=cfg.weight_decay)

    def upper_input(frozen, tokens):
        positions = jnp.broadcast_to(jnp.arange(tokens.shape[1]), tokens.shape)
        x = gm.embed(frozen, tokens)
        if start > 0:
            x = gm.run_layers(hp, x, frozen["lower"], None, positions, 0.0)
        return jax.lax.stop_gradient(x), positions

    def answer_logits(lora, frozen, x, positions, where):
        x = gm.run_layers(hp, x, frozen["upper"], lora, positions, scale)
        picked = jnp.take_along_axis(x, where[..., None], axis=1)  # (B, A, D): only the scored positions
        return gm.head(hp, frozen, picked)

    def loss_fn(lora, frozen, x, positions, batch):
        logits = answer_logits(lora, frozen, x, positions, batch["where"])
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, batch["target"])
        return (ce * batch["mask"]).sum() / jnp.maximum(batch["mask"].sum(), 1.0)

    @jax.jit
    def train_step(lora, opt_state, frozen, batch):
        x, positions = upper_input(frozen, batch["tokens"])
        loss, grads = jax.value_and_grad(loss_fn)(lora, frozen, x, positions, batch)
        updates, opt_state = optimizer.update(grads, opt_state, lora)
        return optax.apply_updates(lora, updates), opt_state, loss

    @jax.jit
    def eval_batch(lora, frozen, batch):
        """Per example: whether every answer token is the argmax (= greedy exact match), and its loss."""
        x, positions = upper_input(frozen, batch["tokens"])
        logits = answer_logits(lora, frozen, x, positions, batch["where"])
        ok = (jnp.argmax(logits, -1) == batch["target"]) | (batch["mask"] == 0)
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, batch["target"]) * batch["mask"]
        return ok.all(-1), ce.sum(-1) / jnp.maximum(batch["mask"].sum(-1), 1.0)

    return optimizer, train_step, eval_batch


def frozen_weights(hp, params, spec) -> dict:
    """The base's weights as the step takes them: embedding and norm, the stacked blocks below and above the LoRA."""
    from planner import gguf_model as gm

    lower, upper = gm.split_layers(params["layers"], gm.lora_start(hp, spec))
    frozen = {k: jnp.asarray(v) for k, v in params.items() if k != "layers"}
    frozen["lower"] = jax.tree.map(jnp.asarray, lower)
    frozen["upper"] = jax.tree.map(jnp.asarray, upper)
    return frozen


def evaluate(eval_batch, lora, frozen, heldout: list[Encoded], batch_size: int) -> dict:
    """Greedy exact-match share (all, one-step, multi-step) and mean loss on the held-out examples."""
    order = np.argsort([len(e.prompt) + len(e.answer) for e in heldout], kind="stable")
    ok, loss = np.zeros(len(heldout), bool), np.zeros(len(heldout))
    for i in range(0, len(order), batch_size):
        ids = order[i : i + batch_size]
        batch = pad_batch([heldout[j] for j in ids], batch_size)
        hit, ce = eval_batch(lora, frozen, batch)
        ok[ids], loss[ids] = np.asarray(hit)[: len(ids)], np.asarray(ce)[: len(ids)]
    multi = np.array([e.steps > 1 for e in heldout])
    share = lambda m: float(ok[m].mean()) if m.any() else float("nan")  # noqa: E731
    return dict(exact=share(np.ones_like(multi)), exact_one=share(~multi), exact_multi=share(multi), loss=float(loss.mean()))


# --- the run --------------------------------------------------------------------------------

CURVE_FIELDS = ("step", "examples", "wall_s", "examples_per_s", "loss", "lr")
EVAL_FIELDS = ("step", "examples", "wall_s", "exact", "exact_one", "exact_multi", "loss")


@dataclasses.dataclass
class Prepared:
    """What a run trains on: the base model, its tokenizer and the encoded examples."""

    base: Path
    hp: object
    params: dict
    data: list[Encoded]
    heldout: list[Encoded]
    init_lora: dict | None = None  # --init-adapter's params


def prepare(cfg: FinetuneConfig, log=print, resume: bool = False) -> Prepared:
    """Load the base model (and `init_adapter`, unless resuming) and draw, label and encode the held-out and
    training scenes (disjoint texts)."""
    from planner import gguf_model as gm
    from planner.models import resolve_model

    t0 = time.perf_counter()
    base = resolve_model(None if cfg.base in ("smollm2", "") else cfg.base)
    hp, params = gm.load_gguf(base)
    tok = gm.tokenizer(base)
    spec = cfg.lora_spec()
    gm.lora_start(hp, spec)  # refuse more LoRA layers than the model has, before any data work
    init_lora = start_adapter(cfg.init_adapter, hp, spec, jax.random.key(cfg.seed)) if cfg.init_adapter and not resume else None
    exclude = excluded_texts()
    shares = dict(one_step_share=cfg.one_step_share, all_kinds_share=cfg.all_kinds_share, main_share=cfg.main_share,
                  main_rooms=cfg.main_room_counts, main_p_locked=cfg.main_p_locked, clutter_share=cfg.clutter_share,
                  long_share=cfg.long_share)
    heldout_pairs = labelled_scenes(cfg.heldout, cfg.seed + 1000, exclude=exclude, **shares)
    train_pairs = labelled_scenes(cfg.examples, cfg.seed, exclude=exclude, **shares)
    fmt = dict(answer_format=cfg.answer_format, scene_format=cfg.scene_format)
    out = Prepared(base, hp, params, [encode(tok, t, p, **fmt) for t, p in train_pairs],
                   [encode(tok, t, p, **fmt) for t, p in heldout_pairs], init_lora)
    lengths = np.array([len(e.prompt) + len(e.answer) for e in out.data])
    plan_lengths = np.bincount([e.steps for e in out.data])
    log(f"{TAG} {base.name}: {hp.n_layer} blocks, LoRA rank {spec.rank} on {','.join(spec.targets)} of the upper "
        f"{spec.n_layers}; {len(out.data)} training scenes (plan lengths {dict((i, int(c)) for i, c in enumerate(plan_lengths) if c)}), "
        f"{len(out.heldout)} held-out; tokens per example {int(lengths.mean())} mean, {int(lengths.max())} max; "
        f"ready in {time.perf_counter() - t0:.0f} s")  # fmt: skip
    return out


def step_schedule(cfg: FinetuneConfig, data: list[Encoded]) -> list[np.ndarray]:
    """Every step's example indices, all epochs: a function of the seed, so a resumed run takes the same batches."""
    lengths = np.array([len(e.prompt) + len(e.answer) for e in data])
    return [b for epoch in range(cfg.epochs)
            for b in length_sorted(epoch_batches(len(data), cfg.batch_size, cfg.seed, epoch), lengths, cfg.batch_size)]  # fmt: skip


def start_adapter(path: str, hp, spec, key=None) -> dict:
    """The LoRA params of an adapter file ("default": the committed one) to continue training from.

    The file may cover fewer blocks than `spec` (same rank, alpha and targets): its blocks stay the upper ones
    and the blocks added below start as `init_lora` starts (B = 0), so the run starts at the file's model."""
    from planner import gguf_model as gm
    from planner.models import PACKAGED_ADAPTER

    path = PACKAGED_ADAPTER if path == "default" else Path(path)
    if not path.is_file():
        raise ValueError(f"--init-adapter: no such file {path}")
    saved, params = gm.read_lora_adapter(path, hp)
    if dataclasses.replace(saved, n_layers=spec.n_layers) != spec or saved.n_layers > spec.n_layers:
        raise ValueError(f"--init-adapter: {path} is rank {saved.rank}, alpha {saved.alpha}, {saved.n_layers} layers, "
                         f"targets {','.join(saved.targets)}; this run asks for {spec.rank}, {spec.alpha}, {spec.n_layers} "
                         f"(at least as many), {','.join(spec.targets)}")  # fmt: skip
    params = jax.tree.map(jnp.asarray, params)
    extra = spec.n_layers - saved.n_layers
    if extra == 0:
        return params
    shapes = {t: jax.ShapeDtypeStruct((extra, params[t]["b"].shape[1], params[t]["a"].shape[2]), jnp.float32) for t in spec.targets}
    fresh = gm.init_lora(jax.random.key(0) if key is None else key, hp, {"layers": shapes}, dataclasses.replace(spec, n_layers=extra))
    return {t: {p: jnp.concatenate([fresh[t][p], params[t][p]]) for p in ("a", "b")} for t in spec.targets}


def _fresh_or_resumed(folder: RunFolder, resume: bool, lora, opt_state, config: dict, log):
    """(lora, opt_state, step, wall seconds) to continue from: the newest checkpoint with the CSVs cut to
    it, or the fresh start with a new folder."""
    if not resume:
        folder.start_fresh(csv_names=("curve.csv", "eval.csv"))
        folder.write_config(config)
        return lora, opt_state, 0, 0.0
    restored = ckpt.load(folder.resume_step(), params_like=lora, opt_state_like=opt_state)
    done = int(restored.meta["step"])
    folder.cut_csv("curve.csv", "step", done)
    folder.cut_csv("eval.csv", "step", done)
    log(f"{TAG} resumed from {restored.path} at step {done}")
    return restored.params, restored.opt_state, done, float(restored.meta.get("wall_s", 0.0))


def train(cfg: FinetuneConfig, out: str, resume: bool = False, steps: int | None = None, time_limit_s: float | None = None,
          ckpt_minutes: float = 5.0, log=print, command: str = "") -> dict:  # fmt: skip
    """Fine-tune and write `<out>/adapter.gguf`; `steps` stops early (a smoke run), `time_limit_s` stops
    resumably. Returns the last eval and where the adapter is."""
    from planner import gguf_model as gm

    folder = RunFolder(out, TAG, log=log)
    folder.check_writable()
    spec = cfg.lora_spec()
    total = cfg.steps if steps is None else min(steps, cfg.steps)
    run = prepare(cfg, log, resume)
    hp = run.hp
    frozen = frozen_weights(hp, run.params, spec)
    run.params = {}
    optimizer, train_step, eval_batch = make_functions(hp, spec, cfg)
    lora = run.init_lora
    if lora is None:
        lora = gm.init_lora(jax.random.key(cfg.seed), hp, {"layers": {t: frozen["upper"][t] for t in spec.targets}}, spec)
    opt_state = optimizer.init(lora)
    config = dict(network=dict(kind="gguf-lora", base=run.base.name, **dataclasses.asdict(spec)), finetune=dataclasses.asdict(cfg))
    lora, opt_state, done, wall0 = _fresh_or_resumed(folder, resume, lora, opt_state, dict(config, command=command), log)
    curve = folder.csv("curve.csv", CURVE_FIELDS)
    evals = folder.csv("eval.csv", EVAL_FIELDS)
    per_epoch = math.ceil(len(run.data) / cfg.batch_size)
    schedule = step_schedule(cfg, run.data)
    lr_at = cfg.lr_schedule()
    last_eval: dict = {}

    def save(step: int, wall: float):
        ckpt.save(Path(out) / ckpt.CKPT_DIR, step, lora, config, dict(step=step, wall_s=wall, command=command,
                  eval=last_eval), opt_state=opt_state, max_to_keep=2)  # fmt: skip
        gm.write_lora_adapter(Path(out) / ADAPTER_FILE, hp, spec, jax.tree.map(np.asarray, lora),
                              answer_format=cfg.answer_format, scene_format=cfg.scene_format)

    def run_eval(step: int, wall: float):
        nonlocal last_eval
        t = time.perf_counter()
        last_eval = evaluate(eval_batch, lora, frozen, run.heldout, cfg.batch_size)
        evals.write(dict(step=step, examples=step * cfg.batch_size, wall_s=f"{wall:.1f}",
                         **{k: f"{v:.4f}" for k, v in last_eval.items()}))  # fmt: skip
        log(f"{TAG} eval at step {step}: exact {last_eval['exact']:.3f} (one-step {last_eval['exact_one']:.3f}, "
            f"multi-step {last_eval['exact_multi']:.3f}), loss {last_eval['loss']:.4f} [{time.perf_counter() - t:.0f} s]")

    losses = []
    with HostLoop(TAG, total, done=done, time_limit_s=time_limit_s, ckpt_minutes=ckpt_minutes, log_seconds=30, log=log) as loop:
        while loop.running():
            step = loop.done
            batch = pad_batch([run.data[i] for i in schedule[step]], cfg.batch_size)
            t = time.perf_counter()
            lora, opt_state, loss = train_step(lora, opt_state, frozen, batch)
            loss = float(loss)
            if not math.isfinite(loss):
                raise TrainingDiverged(f"{TAG} loss {loss} at step {step + 1}; the last checkpoint is kept")
            loop.advance(1, len(schedule[step]), time.perf_counter() - t)
            losses.append(loss)
            wall = wall0 + loop.elapsed_s
            if loop.log_due():
                rate = loop.rate
                curve.write(dict(step=loop.done, examples=loop.done * cfg.batch_size, wall_s=f"{wall:.1f}",
                                 examples_per_s=f"{rate:.3f}" if rate else "", loss=f"{np.mean(losses):.5f}",
                                 lr=f"{float(lr_at(loop.done)):.3g}"))  # fmt: skip
                log(f"{TAG} step {loop.done}/{total} (epoch {(loop.done - 1) // per_epoch + 1}) loss {np.mean(losses):.4f} "
                    f"{f'{rate:.2f} examples/s' if rate else 'compiling'} {loop.eta(cfg.batch_size)}")  # fmt: skip
                losses = []
            if loop.done % cfg.eval_every == 0 or loop.done == total:
                run_eval(loop.done, wall)
            if loop.checkpoint_due():
                save(loop.done, wall)
        if loop.done > done:
            if not last_eval or loop.stop_reason is not None:
                run_eval(loop.done, wall0 + loop.elapsed_s)
            if loop.final_save_due(done):  # not when a periodic checkpoint just saved this step
                save(loop.done, wall0 + loop.elapsed_s)
        exit_code, finished = loop.exit_code, loop.done
    folder.close()
    _plot(Path(out))
    log(f"{TAG} {'done' if finished >= total else f'stopped at step {finished}/{total} (--resume continues)'}; "
        f"adapter {Path(out) / ADAPTER_FILE}")
    return dict(last_eval, step=finished, adapter=str(Path(out) / ADAPTER_FILE), exit_code=exit_code)


def _plot(out: Path):
    train_cols, eval_cols = curves.read_columns(out / "curve.csv"), curves.read_columns(out / "eval.csv")
    if not train_cols or not eval_cols:
        return
    fig, axes = curves.new_figure(2, (9, 3.2))
    axes[0].semilogy(train_cols["examples"], train_cols["loss"], label="training loss (plan tokens)")
    axes[0].semilogy(eval_cols["examples"], eval_cols["loss"], label="held-out loss")
    for name, label in (("exact", "held-out exact"), ("exact_multi", "multi-step"), ("exact_one", "one-step")):
        axes[1].plot(eval_cols["examples"], eval_cols[name], label=label)
    curves.finish_axes(axes, "examples")
    curves.save_png(fig, out / "curve.png")


def main(argv=None) -> int:
    """Exit codes: 0 done (or stopped by --time-limit), 1 diverged, 2 bad input, 130 / 143 stopped by a signal."""
    p = argparse.ArgumentParser(prog="train/finetune_planner.py", description=__doc__.split("\n\n")[0])
    flags = cli.add_config_flags(p, FinetuneConfig, title="fine-tuning (FinetuneConfig)")
    p.add_argument("--out", default="runs/planner-lora", help="run directory (default: runs/planner-lora)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    p.add_argument("--steps", type=int, default=None, help="stop after this many steps (a smoke run; default: all)")
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES", help="checkpoint and stop after this long")
    p.add_argument("--ckpt-minutes", type=float, default=5.0, help="checkpoint (and write the adapter) this often")
    args = p.parse_args(argv)
    command = ("python train/finetune_planner.py " + " ".join(argv if argv is not None else sys.argv[1:])).strip()
    try:
        if args.steps is not None and args.steps < 1:
            raise ValueError(f"--steps must be at least 1, got {args.steps}")
        if args.resume:
            saved = ckpt.load(ckpt.resume_step_dir(args.out)).config
            if "finetune" not in saved:
                raise ValueError(f"--resume: {args.out} is not a train/finetune_planner.py run")
            cfg = FinetuneConfig(**saved["finetune"])
            if bad := cli.conflicts(args, flags, cfg):
                raise ValueError(f"--resume continues {args.out} with its saved config; these flags would change it: {', '.join(bad)}")
        else:
            cfg = cli.config_from_flags(FinetuneConfig, args, flags)
        time_limit = None if args.time_limit is None else 60 * args.time_limit
        result = train(cfg, args.out, resume=args.resume, steps=args.steps, time_limit_s=time_limit,
                       ckpt_minutes=args.ckpt_minutes, command=command)  # fmt: skip
    except (ckpt.CheckpointError, ValueError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return EXIT_USAGE
    except TrainingDiverged as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    return result["exit_code"]


if __name__ == "__main__":
    sys.exit(main())
