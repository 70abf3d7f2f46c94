"""LoRA fine-tuning of the planner's GGUF model on (scene text -> shortest plan), in JAX.

    python train/finetune_planner.py --out runs/planner-lora              # the embedded SmolLM2-135M
    python train/finetune_planner.py --out runs/planner-lora --resume     # continue a stopped run
    python train/finetune_planner.py --out runs/x --examples 64 --steps 4 # a smoke run

Data: complex scenes from jaxgrid's generator (1-4 rooms, locked doors, keys in boxes, decoy
doors; "go to goal" worlds and worlds of every subtask kind), labelled by the symbolic planner
(`planner.symbolic.shortest_plan`), one-step scenes kept at `one_step_share` (the generator
makes ~80% of them). Scenes whose text equals a held-out, benchmark or paper scene are dropped,
so the paper's 15 scenes and benchmarks/planner.py's generated set (seed 0) are never trained on.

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
from train.run_folder import EXIT_DIVERGED, EXIT_USAGE, HostLoop, RunFolder, TrainingDiverged

TAG = "[finetune]"
SEQ_MULTIPLE, ANSWER_MULTIPLE = 32, 16
ADAPTER_FILE = "adapter.gguf"
BENCHMARK_SEED, BENCHMARK_SCENES = 0, 1000  # benchmarks/planner.py's generated set (seed 0): never trained on
GENERATOR_BATCH = 2000  # scenes drawn per generator call while filling the shares


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """One fine-tuning run."""

    base: str = cli.config_field("smollm2", "base GGUF model: a path, or smollm2 for the embedded model")
    examples: int = cli.config_field(2600, "training examples (distinct scenes)")
    epochs: int = cli.config_field(2, "passes over the training examples")
    heldout: int = cli.config_field(160, "held-out scenes for the periodic eval (other seeds)")
    one_step_share: float = cli.config_field(0.3, "share of one-step plans among the training and held-out scenes")
    all_kinds_share: float = cli.config_field(0.35, "share of scenes whose mission is any subtask (the rest: go to goal)")
    batch_size: int = cli.config_field(8, "examples per step")
    lr: float = cli.config_field(1e-3, "AdamW peak learning rate (linear warm-up, cosine decay to 10%)")
    warmup_steps: int = cli.config_field(20, "linear warm-up steps")
    weight_decay: float = cli.config_field(0.0, "AdamW weight decay on the LoRA parameters")
    lora_rank: int = cli.config_field(16, "LoRA rank")
    lora_alpha: float = cli.config_field(32.0, "LoRA alpha (the update is scaled by alpha / rank)")
    lora_layers: int = cli.config_field(10, "LoRA on the upper N blocks (the blocks below run without gradient)")
    lora_targets: str = cli.config_field("q,k,v,o,gate,up,down", "the linears that get adapters, comma-separated")
    eval_every: int = cli.config_field(50, "held-out eval every N steps")
    seed: int = cli.config_field(1, "scene and initialisation seed (the held-out scenes use seed + 1000)")

    def __post_init__(self):
        for name in ("examples", "epochs", "heldout", "batch_size", "lora_rank", "lora_layers", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("one_step_share", "all_kinds_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.lr > 0 or self.warmup_steps < 0 or self.weight_decay < 0:
            raise ValueError("lr must be positive, warmup_steps and weight_decay non-negative")
        if self.seed == BENCHMARK_SEED or self.seed + 1000 == BENCHMARK_SEED:
            raise ValueError(f"seed {BENCHMARK_SEED} is benchmarks/planner.py's held-out set; choose another")
        self.lora_spec()  # validates the targets

    @property
    def steps(self) -> int:
        return self.epochs * math.ceil(self.examples / self.batch_size)

    def lora_spec(self):
        from planner.gguf_model import LoraSpec

        targets = tuple(t.strip() for t in self.lora_targets.split(",") if t.strip())
        return LoraSpec(rank=self.lora_rank, alpha=self.lora_alpha, n_layers=self.lora_layers, targets=targets)


# --- data ---------------------------------------------------------------------------------


def world_params():
    """The two worlds scenes come from: go-to-goal complex missions, and every subtask kind behind locked doors."""
    import jaxgrid

    goal = jaxgrid.params_for_task("complex", room_counts=(1, 2, 3, 4), decoy_doors=True)
    kinds = jaxgrid.EnvParams(room_counts=(1, 2, 3, 4), all_doors_open=False, decoy_doors=True)
    return goal, kinds


def generated_scenes(params, seed: int, n: int) -> list:
    """The first `n` scenes (`jaxgrid.scene.Scene`) the generator makes from `PRNGKey(seed)` split n ways."""
    import jaxgrid
    from jaxgrid.scene import scene_from_state

    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    states = jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda k: jaxgrid.generate(k, params)))(keys))
    return [scene_from_state(jax.tree.map(lambda x: x[i], states)) for i in range(n)]


def excluded_texts() -> set[str]:
    """Canonical texts never trained on: the paper's scenes and benchmarks/planner.py's generated set."""
    import jaxgrid
    from jaxgrid.scene import scene_text
    from planner.paper import paper_scenes
    from planner.scene_io import canonical_text

    out = {canonical_text(p.text) for p in paper_scenes()}
    bench = generated_scenes(jaxgrid.params_for_task("complex"), BENCHMARK_SEED, BENCHMARK_SCENES)
    return out | {canonical_text(scene_text(s)) for s in bench}


def labelled_scenes(n: int, seed: int, one_step_share: float, all_kinds_share: float, exclude: set[str]) -> list[tuple[str, tuple]]:
    """`n` distinct (scene text, shortest plan) pairs, with the asked shares of one-step plans and of
    any-subtask worlds; texts in `exclude` are skipped (and every chosen text is added to it)."""
    from jaxgrid.scene import scene_text
    from planner.scene_io import canonical_text
    from planner.symbolic import shortest_plan

    goal, kinds = world_params()
    want = {}
    n_kinds = round(n * all_kinds_share)
    for world, count in (("kinds", n_kinds), ("goal", n - n_kinds)):
        one = round(count * one_step_share)
        want[world, True], want[world, False] = one, count - one
    got = {k: [] for k in want}
    rounds = 0
    while any(len(got[k]) < want[k] for k in want):
        for world, params in (("goal", goal), ("kinds", kinds)):
            if all(len(got[world, one]) >= want[world, one] for one in (True, False)):
                continue
            for scene in generated_scenes(params, seed * 1_000_003 + rounds * 2 + (world == "kinds"), GENERATOR_BATCH):
                plan = shortest_plan(scene)
                text = scene_text(scene)
                key = canonical_text(text)
                bucket = (world, plan is not None and len(plan) == 1)
                if plan is None or key in exclude or len(got[bucket]) >= want[bucket]:
                    continue
                exclude.add(key)
                got[bucket].append((text, plan))
        rounds += 1
        if rounds > 200:
            raise RuntimeError(f"could not draw {n} distinct scenes with these shares")
    out = [pair for k in want for pair in got[k]]
    order = np.random.default_rng(seed).permutation(len(out))
    return [out[i] for i in order]


@dataclasses.dataclass(frozen=True)
class Encoded:
    """One example as token ids: the prompt (compact chat) and the answer (plan lines + end of turn)."""

    prompt: tuple[int, ...]
    answer: tuple[int, ...]
    steps: int


def encode(tok, text: str, plan: tuple) -> Encoded:
    from planner.base import format_plan
    from planner.llama import chat_tokens
    from planner.prompt import compact_messages

    prompt = chat_tokens(tok, compact_messages(text))
    answer = tok.tokenize(format_plan(plan).encode("utf-8"), add_bos=False, special=False) + [tok.token_eos()]
    return Encoded(tuple(prompt), tuple(answer), len(plan))


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def pad_batch(examples: list[Encoded], batch_size: int) -> dict:
    """Arrays of one batch, right-padded: tokens (B, T) (prompt + answer), `where` (B, A) the positions whose
    next-token logits are scored, `target` (B, A), `mask` (B, A); T and A rounded up to fixed multiples.
    A short last batch is filled with masked copies of its first example (the shape stays a bucket's)."""
    lengths = [len(e.prompt) + len(e.answer) for e in examples]
    t = _round_up(max(lengths), SEQ_MULTIPLE)
    a = _round_up(max(len(e.answer) for e in examples), ANSWER_MULTIPLE)
    tokens = np.zeros((batch_size, t), np.int32)
    where = np.zeros((batch_size, a), np.int32)
    target = np.zeros((batch_size, a), np.int32)
    mask = np.zeros((batch_size, a), np.float32)
    for row in range(batch_size):
        e = examples[row] if row < len(examples) else examples[0]
        seq = e.prompt + e.answer
        tokens[row, : len(seq)] = seq
        n = len(e.answer)
        where[row, :n] = np.arange(len(e.prompt) - 1, len(e.prompt) - 1 + n)
        target[row, :n] = e.answer
        mask[row, :n] = 1.0 if row < len(examples) else 0.0
    return dict(tokens=tokens, where=where, target=target, mask=mask)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """Example indices of one epoch's batches: a fresh shuffle, each chunk of 16 batches sorted by index
    length order later (`length_sorted`), so a batch holds examples of similar length."""
    order = np.random.default_rng([seed, epoch]).permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


def length_sorted(batches: list[np.ndarray], lengths: np.ndarray, batch_size: int, chunk: int = 16) -> list[np.ndarray]:
    """Within every run of `chunk` batches, regroup the examples by length (less padding, same examples
    per step), keeping the chunks' order so the schedule stays a function of the seed."""
    out = []
    for i in range(0, len(batches), chunk):
        ids = np.concatenate(batches[i : i + chunk])
        ids = ids[np.argsort(lengths[ids], kind="stable")]
        out += [ids[j : j + batch_size] for j in range(0, len(ids), batch_size)]
    return out


# --- the model's jitted pieces ------------------------------------------------------------


def make_functions(hp, spec, cfg: FinetuneConfig, total_steps: int):
    """(optimizer, train_step, eval_batch): the jitted core. The frozen weights are arguments, not constants."""
    from planner import gguf_model as gm

    start = gm.lora_start(hp, spec)
    scale = spec.alpha / spec.rank
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(cfg.warmup_steps, 1), max(total_steps, cfg.warmup_steps + 1), cfg.lr * 0.1)
    optimizer = optax.adamw(schedule, weight_decay=cfg.weight_decay)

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


def train(cfg: FinetuneConfig, out: str, resume: bool = False, steps: int | None = None, time_limit_s: float | None = None,
          ckpt_minutes: float = 5.0, log=print, command: str = "") -> dict:  # fmt: skip
    """Fine-tune and write `<out>/adapter.gguf`; `steps` stops early (a smoke run), `time_limit_s` stops
    resumably. Returns the last eval and where the adapter is."""
    from planner import gguf_model as gm
    from planner.models import resolve_model

    folder = RunFolder(out, TAG, log=log)
    folder.check_writable()
    base = resolve_model(None if cfg.base in ("smollm2", "") else cfg.base)
    spec = cfg.lora_spec()
    total = cfg.steps if steps is None else min(steps, cfg.steps)

    t0 = time.perf_counter()
    hp, params = gm.load_gguf(base)
    tok = gm.tokenizer(base)
    gm.lora_start(hp, spec)  # refuse more LoRA layers than the model has, before any data work
    exclude = excluded_texts()
    heldout_pairs = labelled_scenes(cfg.heldout, cfg.seed + 1000, cfg.one_step_share, cfg.all_kinds_share, exclude)
    train_pairs = labelled_scenes(cfg.examples, cfg.seed, cfg.one_step_share, cfg.all_kinds_share, exclude)
    heldout = [encode(tok, t, p) for t, p in heldout_pairs]
    data = [encode(tok, t, p) for t, p in train_pairs]
    lengths = np.array([len(e.prompt) + len(e.answer) for e in data])
    plan_lengths = np.bincount([e.steps for e in data])
    log(f"{TAG} {base.name}: {hp.n_layer} blocks, LoRA rank {spec.rank} on {','.join(spec.targets)} of the upper "
        f"{spec.n_layers}; {len(data)} training scenes (plan lengths {dict((i, int(c)) for i, c in enumerate(plan_lengths) if c)}), "
        f"{len(heldout)} held-out; tokens per example {int(lengths.mean())} mean, {int(lengths.max())} max; "
        f"ready in {time.perf_counter() - t0:.0f} s")  # fmt: skip

    frozen = frozen_weights(hp, params, spec)
    del params
    optimizer, train_step, eval_batch = make_functions(hp, spec, cfg, cfg.steps)
    lora = gm.init_lora(jax.random.key(cfg.seed), hp, {"layers": {t: frozen["upper"][t] for t in spec.targets}}, spec)
    opt_state = optimizer.init(lora)
    config = dict(network=dict(kind="gguf-lora", base=base.name, **dataclasses.asdict(spec)), finetune=dataclasses.asdict(cfg))
    done, wall0 = 0, 0.0
    if resume:
        restored = ckpt.load(folder.resume_step(), params_like=lora, opt_state_like=opt_state)
        lora, opt_state = restored.params, restored.opt_state
        done, wall0 = int(restored.meta["step"]), float(restored.meta.get("wall_s", 0.0))
        folder.cut_csv("curve.csv", "step", done)
        folder.cut_csv("eval.csv", "step", done)
        log(f"{TAG} resumed from {restored.path} at step {done}")
    else:
        folder.start_fresh(csv_names=("curve.csv", "eval.csv"))
        folder.write_config(dict(config, command=command))
    curve = folder.csv("curve.csv", CURVE_FIELDS)
    evals = folder.csv("eval.csv", EVAL_FIELDS)
    per_epoch = math.ceil(len(data) / cfg.batch_size)
    schedule = [b for epoch in range(cfg.epochs)
                for b in length_sorted(epoch_batches(len(data), cfg.batch_size, cfg.seed, epoch), lengths, cfg.batch_size)]  # fmt: skip
    last_eval: dict = {}

    def save(step: int, wall: float):
        ckpt.save(Path(out) / ckpt.CKPT_DIR, step, lora, config, dict(step=step, wall_s=wall, command=command,
                  eval=last_eval), opt_state=opt_state, max_to_keep=2)  # fmt: skip
        gm.write_lora_adapter(Path(out) / ADAPTER_FILE, hp, spec, jax.tree.map(np.asarray, lora))

    def run_eval(step: int, wall: float):
        nonlocal last_eval
        t = time.perf_counter()
        last_eval = evaluate(eval_batch, lora, frozen, heldout, cfg.batch_size)
        evals.write(dict(step=step, examples=step * cfg.batch_size, wall_s=f"{wall:.1f}",
                         **{k: f"{v:.4f}" for k, v in last_eval.items()}))  # fmt: skip
        log(f"{TAG} eval at step {step}: exact {last_eval['exact']:.3f} (one-step {last_eval['exact_one']:.3f}, "
            f"multi-step {last_eval['exact_multi']:.3f}), loss {last_eval['loss']:.4f} [{time.perf_counter() - t:.0f} s]")

    losses = []
    with HostLoop(TAG, total, done=done, time_limit_s=time_limit_s, ckpt_minutes=ckpt_minutes, log_seconds=30, log=log) as loop:
        while loop.running():
            step = loop.done
            batch = pad_batch([data[i] for i in schedule[step]], cfg.batch_size)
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
                lr = float(optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(cfg.warmup_steps, 1),
                                                              max(cfg.steps, cfg.warmup_steps + 1), cfg.lr * 0.1)(loop.done))  # fmt: skip
                curve.write(dict(step=loop.done, examples=loop.done * cfg.batch_size, wall_s=f"{wall:.1f}",
                                 examples_per_s=f"{rate:.3f}" if rate else "", loss=f"{np.mean(losses):.5f}", lr=f"{lr:.3g}"))  # fmt: skip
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
        exit_code = loop.exit_code
        finished = loop.done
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
