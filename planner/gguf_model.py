"""A llama-architecture GGUF model in pure JAX: read, dequantise, run, and LoRA on top.

Why it exists: the planner's model is fine-tuned in JAX (train/finetune_planner.py) on
exactly the weights llama.cpp runs at plan time, so train-time and run-time models are
the same numbers up to llama.cpp's activation quantisation. The weights come from the
GGUF file through the `gguf` package (the `finetune` extra), dequantised to float32;
tokens come from llama.cpp's own tokenizer (`tokenizer`), so both sides see one
token sequence.

Layout notes (checked by tests/test_planner_gguf_model.py against llama.cpp's logits):
- GGUF stores a linear as ne = [in, out]; `gguf` hands it back as a numpy (out, in)
  matrix, so a layer is `x @ W.T`.
- llama.cpp's converter permutes Q and K of llama models so that RoPE rotates
  adjacent pairs (x[2i], x[2i+1]) ("normal" rope), not the two halves as in HF.
- No `output.weight` tensor means the head is tied to `token_embd.weight`.

LoRA (`init_lora`, `write_lora_adapter`): per adapted linear, A (rank, in) and
B (out, rank), B zero at init; the layer computes W x + (alpha / rank) B A x, which is
llama.cpp's `build_lora_mm` at adapter scale 1. The adapter file stores A with
ne = [in, rank] and B with ne = [rank, out], as llama.cpp's loader checks. `merge_loras` sums
adapters' updates into one LoRA (train/merge_planner_adapters.py).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# Our short names for the seven linears of a block, and their GGUF tensor names.
LINEARS = {
    "q": "attn_q",
    "k": "attn_k",
    "v": "attn_v",
    "o": "attn_output",
    "gate": "ffn_gate",
    "up": "ffn_up",
    "down": "ffn_down",
}


class GGUFModelError(ValueError):
    """A GGUF file this module cannot run (not llama-like, missing tensors); the message says which."""


@dataclass(frozen=True)
class HParams:
    """The shapes and constants of a llama-architecture model, from the GGUF metadata."""

    arch: str
    n_layer: int
    n_embd: int
    n_ff: int
    n_head: int
    n_head_kv: int
    head_dim: int
    n_vocab: int
    rope_base: float
    rms_eps: float
    tied: bool


def _field(reader, key: str, default=None):
    field = reader.fields.get(key)
    if field is None:
        if default is None:
            raise GGUFModelError(f"GGUF metadata has no {key!r}")
        return default
    return field.contents()


def read_hparams(reader) -> HParams:
    """HParams from an open `gguf.GGUFReader`."""
    arch = _field(reader, "general.architecture")
    names = {t.name for t in reader.tensors}
    n_embd = int(_field(reader, f"{arch}.embedding_length"))
    n_head = int(_field(reader, f"{arch}.attention.head_count"))
    token_types = reader.fields.get("tokenizer.ggml.tokens")
    n_vocab = int(_field(reader, f"{arch}.vocab_size", len(token_types.data) if token_types is not None else None))
    return HParams(
        arch=arch,
        n_layer=int(_field(reader, f"{arch}.block_count")),
        n_embd=n_embd,
        n_ff=int(_field(reader, f"{arch}.feed_forward_length")),
        n_head=n_head,
        n_head_kv=int(_field(reader, f"{arch}.attention.head_count_kv", n_head)),
        head_dim=int(_field(reader, f"{arch}.rope.dimension_count", n_embd // n_head)),
        n_vocab=n_vocab,
        rope_base=float(_field(reader, f"{arch}.rope.freq_base", 10000.0)),
        rms_eps=float(_field(reader, f"{arch}.attention.layer_norm_rms_epsilon")),
        tied="output.weight" not in names,
    )


@functools.lru_cache(maxsize=4)
def _cached_reader(path: str, identity: tuple):
    import gguf

    return gguf.GGUFReader(path)


def open_reader(path: str | Path):
    """A `gguf.GGUFReader` of the file, shared between calls while the file is unchanged (same inode, size and
    modification time): building one parses every metadata field, a ~100k-entry tokenizer included (seconds), and
    the tensors it maps are read-only views, so sharing it is safe."""
    path = str(Path(path).resolve())
    st = os.stat(path)
    return _cached_reader(path, (st.st_ino, st.st_size, st.st_mtime_ns))


def load_gguf(path: str | Path) -> tuple[HParams, dict]:
    """(HParams, params) of a llama-architecture GGUF file, every tensor dequantised to float32.

    params: {"embed": (V, D), "norm": (D,), "head": (V, D) or absent when tied,
    "layers": {"attn_norm", "ffn_norm": (L, D); "q", "k", "v", "o", "gate", "up", "down": (L, out, in)}}.
    Layers are stacked on a leading axis so the forward scans over them (one compile for all).
    """
    import gguf

    reader = open_reader(path)
    hp = read_hparams(reader)
    if hp.arch != "llama":
        raise GGUFModelError(f"architecture {hp.arch!r} is not supported here (llama only)")
    tensors = {t.name: t for t in reader.tensors}

    def get(name: str) -> np.ndarray:
        if name not in tensors:
            raise GGUFModelError(f"GGUF file has no tensor {name!r}")
        t = tensors[name]
        return np.asarray(gguf.quants.dequantize(t.data, t.tensor_type), dtype=np.float32).reshape(tuple(int(n) for n in reversed(t.shape)))

    layers = {"attn_norm": [], "ffn_norm": [], **{short: [] for short in LINEARS}}
    for i in range(hp.n_layer):
        layers["attn_norm"].append(get(f"blk.{i}.attn_norm.weight"))
        layers["ffn_norm"].append(get(f"blk.{i}.ffn_norm.weight"))
        for short, name in LINEARS.items():
            layers[short].append(get(f"blk.{i}.{name}.weight"))
    params = {
        "embed": get("token_embd.weight"),
        "norm": get("output_norm.weight"),
        "layers": {name: np.stack(values) for name, values in layers.items()},
    }
    if not hp.tied:
        params["head"] = get("output.weight")
    return hp, params


def tokenizer(path: str | Path):
    """llama.cpp's tokenizer of the file (`Llama(vocab_only=True)`): the run-time token ids."""
    import llama_cpp

    return llama_cpp.Llama(model_path=str(path), vocab_only=True, verbose=False)


# -- forward ---------------------------------------------------------------------------------


def rms_norm(x, weight, eps: float):
    return x * jax.lax.rsqrt(jnp.mean(x * x, axis=-1, keepdims=True) + eps) * weight


def rope(x, positions, base: float):
    """llama.cpp's "normal" rope: rotate adjacent pairs. x (B, T, H, Dh), positions (B, T)."""
    dh = x.shape[-1]
    freqs = base ** (-jnp.arange(0, dh, 2, dtype=jnp.float32) / dh)
    angle = positions[..., None].astype(jnp.float32) * freqs  # (B, T, Dh/2)
    cos, sin = jnp.cos(angle)[:, :, None, :], jnp.sin(angle)[:, :, None, :]
    pairs = x.reshape(*x.shape[:-1], dh // 2, 2)
    even, odd = pairs[..., 0], pairs[..., 1]
    return jnp.stack([even * cos - odd * sin, even * sin + odd * cos], axis=-1).reshape(x.shape)


def _linear(x, layer: dict, lora: dict | None, name: str, scale: float):
    y = x @ layer[name].T
    if lora is not None and name in lora:
        a, b = lora[name]["a"], lora[name]["b"]
        y = y + scale * ((x @ a.T) @ b.T)
    return y


def block(hp: HParams, x, layer: dict, lora: dict | None, positions, mask, lora_scale: float):
    """One transformer block. x (B, T, D); mask (B, 1, T, T) boolean, True = may attend."""
    bsz, t, _ = x.shape
    h = rms_norm(x, layer["attn_norm"], hp.rms_eps)
    q = _linear(h, layer, lora, "q", lora_scale).reshape(bsz, t, hp.n_head, hp.head_dim)
    k = _linear(h, layer, lora, "k", lora_scale).reshape(bsz, t, hp.n_head_kv, hp.head_dim)
    v = _linear(h, layer, lora, "v", lora_scale).reshape(bsz, t, hp.n_head_kv, hp.head_dim)
    q, k = rope(q, positions, hp.rope_base), rope(k, positions, hp.rope_base)
    group = hp.n_head // hp.n_head_kv
    q = q.reshape(bsz, t, hp.n_head_kv, group, hp.head_dim)
    scores = jnp.einsum("bqkgd,bskd->bkgqs", q, k) / np.sqrt(hp.head_dim)
    scores = jnp.where(mask[:, :, None], scores, -1e30)
    att = jax.nn.softmax(scores, axis=-1)
    out = jnp.einsum("bkgqs,bskd->bqkgd", att, v).reshape(bsz, t, hp.n_head * hp.head_dim)
    x = x + _linear(out, layer, lora, "o", lora_scale)
    h = rms_norm(x, layer["ffn_norm"], hp.rms_eps)
    gated = jax.nn.silu(_linear(h, layer, lora, "gate", lora_scale)) * _linear(h, layer, lora, "up", lora_scale)
    return x + _linear(gated, layer, lora, "down", lora_scale)


def causal_mask(t: int):
    """(1, 1, T, T): position i attends to positions <= i (right padding needs nothing more)."""
    return jnp.tril(jnp.ones((t, t), dtype=bool))[None, None]


def run_layers(hp: HParams, x, layers: dict, lora_layers: dict | None, positions, lora_scale: float):
    """Scan the stacked `layers` (and their stacked LoRA, if any) over x (B, T, D)."""
    mask = causal_mask(x.shape[1])

    def step(h, sliced):
        layer, lora = sliced
        return block(hp, h, layer, lora, positions, mask, lora_scale), None

    x, _ = jax.lax.scan(step, x, (layers, lora_layers))
    return x


def split_layers(layers: dict, start: int) -> tuple[dict, dict]:
    """The stacked layers below `start` and from `start` up."""
    return jax.tree.map(lambda a: a[:start], layers), jax.tree.map(lambda a: a[start:], layers)


def embed(params: dict, tokens):
    return params["embed"][tokens]


def head(hp: HParams, params: dict, x):
    """Final norm and output head: (B, T, D) -> logits (B, T, V)."""
    x = rms_norm(x, params["norm"], hp.rms_eps)
    return x @ (params["embed"] if hp.tied else params["head"]).T


def forward(hp: HParams, params: dict, tokens, lora: "Lora | None" = None):
    """Logits (B, T, V) float32 for tokens (B, T) int32 at positions 0..T-1, with an optional LoRA."""
    tokens = jnp.asarray(tokens)
    positions = jnp.broadcast_to(jnp.arange(tokens.shape[1]), tokens.shape)
    x = embed(params, tokens)
    if lora is None:
        x = run_layers(hp, x, params["layers"], None, positions, 0.0)
    else:
        lower, upper = split_layers(params["layers"], lora.start)
        if lora.start > 0:
            x = run_layers(hp, x, lower, None, positions, 0.0)
        x = run_layers(hp, x, upper, lora.params, positions, lora.scale)
    return head(hp, params, x)


# -- LoRA ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoraSpec:
    """Which linears of which layers get adapters: the upper `n_layers` blocks, `targets` of LINEARS."""

    rank: int = 8
    alpha: float = 16.0
    n_layers: int = 8
    targets: tuple[str, ...] = tuple(LINEARS)

    def __post_init__(self):
        unknown = [t for t in self.targets if t not in LINEARS]
        if unknown or not self.targets:
            raise ValueError(f"LoRA targets must be a non-empty subset of {sorted(LINEARS)}, got {list(self.targets)}")
        if self.rank < 1 or self.n_layers < 1:
            raise ValueError(f"LoRA rank and n_layers must be at least 1, got {self.rank}, {self.n_layers}")


@dataclass(frozen=True)
class Lora:
    """A LoRA ready for `forward`: params {target: {"a": (N, r, in), "b": (N, out, r)}} for layers start.. start+N-1."""

    params: dict
    start: int
    scale: float


def lora_start(hp: HParams, spec: LoraSpec) -> int:
    if spec.n_layers > hp.n_layer:
        raise ValueError(f"LoRA on {spec.n_layers} layers, but the model has {hp.n_layer}")
    return hp.n_layer - spec.n_layers


def init_lora(key, hp: HParams, params: dict, spec: LoraSpec) -> dict:
    """LoRA params: A ~ N(0, 1/in) (Kaiming-like), B = 0, so the adapted model starts as the base."""
    out = {}
    for i, target in enumerate(spec.targets):
        n_out, n_in = params["layers"][target].shape[1:]
        a = jax.random.normal(jax.random.fold_in(key, i), (spec.n_layers, spec.rank, n_in), jnp.float32) / np.sqrt(n_in)
        out[target] = {"a": a, "b": jnp.zeros((spec.n_layers, n_out, spec.rank), jnp.float32)}
    return out


def make_lora(hp: HParams, spec: LoraSpec, lora_params: dict) -> Lora:
    return Lora(params=lora_params, start=lora_start(hp, spec), scale=spec.alpha / spec.rank)


ADAPTER_DTYPES = ("f16", "f32", "q8_0")  # how write_lora_adapter may store A and B


def write_lora_adapter(path: str | Path, hp: HParams, spec: LoraSpec, lora_params: dict, dtype: str = "f16",
                       answer_format: str = "plan", scene_format: str = "text") -> Path:  # fmt: skip
    """Write a GGUF LoRA adapter that llama.cpp loads with `Llama(lora_path=...)`.

    dtype "f16" halves the file; "f32" keeps the trained values exactly; "q8_0" (llama.cpp's 8-bit blocks of 32,
    which needs a rank that is a multiple of 32) halves f16 again. `answer_format` and `scene_format`
    are stored under `ANSWER_FORMAT_KEY` and `SCENE_FORMAT_KEY` (llama.cpp ignores keys it does not know).
    """
    import gguf

    from planner.models import ANSWER_FORMAT_KEY, SCENE_FORMAT_KEY

    if dtype not in ADAPTER_DTYPES:
        raise ValueError(f"adapter dtype must be one of {', '.join(ADAPTER_DTYPES)}, got {dtype!r}")
    if dtype == "q8_0" and spec.rank % 32:
        raise ValueError(f"a q8_0 adapter needs a rank that is a multiple of 32 (lora_b's rows), got {spec.rank}")

    def stored(array: np.ndarray) -> dict:
        if dtype == "q8_0":
            q8 = gguf.GGMLQuantizationType.Q8_0
            return dict(tensor=gguf.quants.quantize(array.astype(np.float32), q8), raw_dtype=q8)
        return dict(tensor=np.ascontiguousarray(array.astype(np.float16 if dtype == "f16" else np.float32)))

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    writer = gguf.GGUFWriter(str(tmp), hp.arch)
    writer.add_type(gguf.GGUFType.ADAPTER)
    writer.add_string(gguf.Keys.Adapter.TYPE, "lora")
    writer.add_float32(gguf.Keys.Adapter.LORA_ALPHA, float(spec.alpha))
    writer.add_string(ANSWER_FORMAT_KEY, answer_format)
    writer.add_string(SCENE_FORMAT_KEY, scene_format)
    start = lora_start(hp, spec)
    for target in spec.targets:
        a_all, b_all = np.asarray(lora_params[target]["a"]), np.asarray(lora_params[target]["b"])
        for n in range(spec.n_layers):
            name = f"blk.{start + n}.{LINEARS[target]}.weight"
            # numpy (rank, in) is ne = [in, rank]; numpy (out, rank) is ne = [rank, out]: what llama.cpp expects.
            writer.add_tensor(f"{name}.lora_a", **stored(a_all[n]))
            writer.add_tensor(f"{name}.lora_b", **stored(b_all[n]))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    tmp.replace(path)
    return path


def read_lora_adapter(path: str | Path, hp: HParams) -> tuple[LoraSpec, dict]:
    """(LoraSpec, float32 LoRA params) of an adapter written by `write_lora_adapter` (contiguous upper layers)."""
    import gguf

    reader = open_reader(path)
    alpha = float(_field(reader, gguf.Keys.Adapter.LORA_ALPHA))
    by_target: dict[str, dict[int, dict]] = {}
    short = {name: s for s, name in LINEARS.items()}
    for t in reader.tensors:
        base, part = t.name.rsplit(".", 1)
        _, layer, linear, _ = base.split(".")
        arr = np.asarray(gguf.quants.dequantize(t.data, t.tensor_type), np.float32).reshape(tuple(int(n) for n in reversed(t.shape)))
        by_target.setdefault(short[linear], {}).setdefault(int(layer), {})[part[-1]] = arr
    targets = tuple(s for s in LINEARS if s in by_target)
    layers = sorted(by_target[targets[0]])
    rank = by_target[targets[0]][layers[0]]["a"].shape[0]
    spec = LoraSpec(rank=rank, alpha=alpha, n_layers=len(layers), targets=targets)
    if layers != list(range(hp.n_layer - len(layers), hp.n_layer)):
        raise GGUFModelError(f"adapter {path}: layers {layers} are not the model's upper {len(layers)}")
    params = {
        s: {p: np.stack([by_target[s][i][p] for i in layers]) for p in ("a", "b")} for s in targets
    }
    return spec, params


def merge_loras(loras: list[tuple[LoraSpec, dict]], weights: list[float], rank: int | None = None) -> tuple[LoraSpec, dict]:
    """One LoRA whose update is sum_i weights[i] * (alpha_i / rank_i) B_i A_i over the given (spec, params) ("a LoRA soup").

    Exact by default: the A's stacked and the B's side by side (scaled), rank the sum of the ranks; `rank` keeps only
    that many singular directions of each summed update (SVD). Alpha is set to the rank, so llama.cpp's scale is 1.
    The LoRAs must adapt the same linears of the same layers."""
    if len(loras) != len(weights) or not loras:
        raise ValueError(f"merge_loras needs one weight per LoRA, got {len(loras)} LoRAs and {len(weights)} weights")
    first = loras[0][0]
    for spec, _ in loras[1:]:
        if (spec.targets, spec.n_layers) != (first.targets, first.n_layers):
            raise ValueError(f"LoRAs adapt different layers: {first.targets} x {first.n_layers} and {spec.targets} x {spec.n_layers}")
    total = sum(spec.rank for spec, _ in loras)
    if rank is not None and not 1 <= rank <= total:
        raise ValueError(f"merged rank must be between 1 and {total} (the ranks' sum), got {rank}")
    out = {}
    for target in first.targets:
        a = np.concatenate([np.asarray(p[target]["a"], np.float32) for _, p in loras], axis=1)
        b = np.concatenate([w * spec.alpha / spec.rank * np.asarray(p[target]["b"], np.float32)
                            for w, (spec, p) in zip(weights, loras)], axis=2)  # fmt: skip
        if rank is not None and rank < total:
            u, s, vt = np.linalg.svd(b @ a, full_matrices=False)  # per layer: (N, out, in)
            root = np.sqrt(s[:, :rank])
            b, a = u[:, :, :rank] * root[:, None, :], root[:, :, None] * vt[:, :rank, :]
        out[target] = {"a": a, "b": b}
    r = total if rank is None else rank
    return LoraSpec(rank=r, alpha=float(r), n_layers=first.n_layers, targets=first.targets), out
