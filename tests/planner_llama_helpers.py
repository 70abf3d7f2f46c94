"""Skips for tests that need llama-cpp-python and the embedded model, with the reason."""

from __future__ import annotations

import importlib.util

import pytest


def embedded_model_or_skip():
    """Path of the embedded GGUF file, or skip the test saying what is missing."""
    if importlib.util.find_spec("llama_cpp") is None:
        pytest.skip("llama-cpp-python is not installed (pip install 'jaxgrid-planner[planner]')")
    from planner.models import ModelError, embedded_model_path

    try:
        return embedded_model_path()
    except ModelError as err:
        pytest.skip(str(err))


def tiny_llama_gguf(path, source, n_layer: int = 4, n_embd: int = 64, n_ff: int = 128, n_head: int = 4, n_head_kv: int = 2,
                    seed: int = 0):  # fmt: skip
    """Write a llama GGUF of random f32 weights and `n_layer` small blocks that keeps `source`'s tokenizer and chat
    template (every tokenizer.* key copied): what a training loop needs to run, compiled in seconds, not minutes."""
    import gguf
    import numpy as np

    from planner.gguf_model import open_reader

    reader = open_reader(source)  # shared with the other tests that read it
    shapes = {"llama.block_count": n_layer, "llama.embedding_length": n_embd, "llama.feed_forward_length": n_ff,
              "llama.attention.head_count": n_head, "llama.attention.head_count_kv": n_head_kv,
              "llama.rope.dimension_count": n_embd // n_head, "general.file_type": 0}  # fmt: skip
    writer = gguf.GGUFWriter(str(path), "llama")
    for key, field in reader.fields.items():
        if key.startswith("GGUF.") or key == "general.architecture":
            continue  # the writer sets these
        value = shapes.get(key, field.contents())
        sub = field.types[1] if field.types[0] == gguf.GGUFValueType.ARRAY else None
        writer.add_key_value(key, value, field.types[0], sub_type=sub)
    rng = np.random.default_rng(seed)
    n_vocab = int(reader.fields["llama.vocab_size"].contents())
    head_dim = n_embd // n_head

    def tensor(name, *shape, scale=0.05):  # numpy (rows, cols) order; GGUF stores the reverse
        writer.add_tensor(name, (scale * rng.standard_normal(shape)).astype(np.float32))

    tensor("token_embd.weight", n_vocab, n_embd)
    writer.add_tensor("output_norm.weight", np.ones(n_embd, np.float32))
    for i in range(n_layer):
        for norm in ("attn_norm", "ffn_norm"):
            writer.add_tensor(f"blk.{i}.{norm}.weight", np.ones(n_embd, np.float32))
        tensor(f"blk.{i}.attn_q.weight", n_head * head_dim, n_embd)
        tensor(f"blk.{i}.attn_k.weight", n_head_kv * head_dim, n_embd)
        tensor(f"blk.{i}.attn_v.weight", n_head_kv * head_dim, n_embd)
        tensor(f"blk.{i}.attn_output.weight", n_embd, n_head * head_dim)
        tensor(f"blk.{i}.ffn_gate.weight", n_ff, n_embd)
        tensor(f"blk.{i}.ffn_up.weight", n_ff, n_embd)
        tensor(f"blk.{i}.ffn_down.weight", n_embd, n_ff)
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return path
