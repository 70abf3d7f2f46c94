"""The JAX forward of planner/gguf_model.py against llama.cpp on the embedded SmolLM2-135M (Q4_1).

Both sides run the same dequantised Q4_1 weights on the same tokens; llama.cpp also
quantises activations to 8 bits for its Q4_1/Q8_0 dot products and keeps the KV cache
in f16, so the logits differ by a measured amount, not by float rounding:
on this 31-token chat prompt the largest |diff| was 1.73 (logits span about +-40),
1.22 with an f32 KV cache, and the one argmax that differed was a near tie (llama.cpp's
top two 0.26 apart). The bounds below sit above those measurements with margin. With
the other rope convention (HF's rotate-half) the largest |diff| was 26 and half of the
argmaxes differed, so these bounds do tell the conventions apart.

Skipped when llama-cpp-python, gguf or the embedded model is missing.
"""

import importlib.util

import numpy as np
import pytest

from planner_llama_helpers import embedded_model_or_skip

MAX_ABS_DIFF = 2.5  # measured 1.73 (see above)
TIE_MARGIN = 1.0  # argmax must agree wherever llama.cpp's top two logits are further apart than this
MAX_PROB_DIFF = 0.1  # measured 0.037 on the softmax

# Reading the GGUF file (gguf's reader parses the 49k-token vocabulary field by field) and dequantising take
# ~9 s of the module's ~18 s; the two llama.cpp comparisons share that load and one compile.
pytestmark = pytest.mark.slow

TEXT = (
    "<|im_start|>user\nrooms: left, right. the agent is in the left room. a locked blue door joins left and right."
    " mission: go to goal<|im_end|>\n<|im_start|>assistant\n1. pick up"
)


@pytest.fixture(scope="module")
def model():
    path = embedded_model_or_skip()
    if importlib.util.find_spec("gguf") is None:
        pytest.skip("gguf is not installed (pip install 'jaxgrid-planner[finetune]')")
    import jax

    from planner import gguf_model as gm

    hp, params = gm.load_gguf(path)
    params = jax.tree.map(jax.numpy.asarray, params)
    tokens = gm.tokenizer(path).tokenize(TEXT.encode(), add_bos=False, special=True)
    spec = gm.LoraSpec(rank=4, alpha=8.0, n_layers=3, targets=("q", "v", "o", "gate", "down"))
    # One compile serves base and adapted runs: the base is the LoRA with B = 0.
    run = jax.jit(lambda params, lora_params, tokens: gm.forward(hp, params, tokens, gm.make_lora(hp, spec, lora_params)))
    return {"path": path, "hp": hp, "params": params, "tokens": tokens, "spec": spec, "run": run}


def llama_logits(path, tokens, lora_path=None):
    import llama_cpp

    llm = llama_cpp.Llama(model_path=str(path), lora_path=lora_path, logits_all=True, n_ctx=128, n_threads=2, verbose=False)
    llm.eval(tokens)
    return np.array(llm.scores[: len(tokens)])


def assert_close(ours, ref):
    assert ours.shape == ref.shape
    assert np.abs(ours - ref).max() < MAX_ABS_DIFF
    top2 = np.sort(ref, axis=-1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > TIE_MARGIN
    assert clear.sum() >= len(ref) // 2  # the check is not vacuous
    np.testing.assert_array_equal(ours.argmax(-1)[clear], ref.argmax(-1)[clear])

    def softmax(z):
        e = np.exp(z - z.max(-1, keepdims=True))
        return e / e.sum(-1, keepdims=True)

    assert np.abs(softmax(ours) - softmax(ref)).max() < MAX_PROB_DIFF


def zero_lora(m):
    import jax

    from planner import gguf_model as gm

    lora = gm.init_lora(jax.random.key(0), m["hp"], m["params"], m["spec"])
    return lora


def test_hparams_read_from_metadata(model):
    hp = model["hp"]
    assert (hp.arch, hp.n_layer, hp.n_embd, hp.n_ff, hp.n_head, hp.n_head_kv, hp.head_dim) == ("llama", 30, 576, 1536, 9, 3, 64)
    assert (hp.n_vocab, hp.rope_base, hp.tied) == (49152, 100000.0, True)
    assert abs(hp.rms_eps - 1e-5) < 1e-9
    layers = model["params"]["layers"]
    assert layers["q"].shape == (30, 576, 576) and layers["k"].shape == (30, 192, 576)
    assert layers["gate"].shape == (30, 1536, 576) and layers["down"].shape == (30, 576, 1536)
    assert model["params"]["embed"].shape == (49152, 576) and "head" not in model["params"]


def test_jax_logits_match_llama_cpp(model):
    ours = np.asarray(model["run"](model["params"], zero_lora(model), np.array([model["tokens"]]))[0])
    assert_close(ours, llama_logits(model["path"], model["tokens"]))


def test_written_lora_adapter_loads_in_llama_cpp_and_matches_jax(model, tmp_path):
    import jax

    from planner import gguf_model as gm

    hp, spec = model["hp"], model["spec"]
    lora = zero_lora(model)
    keys = iter(jax.random.split(jax.random.key(1), 2 * len(lora)))
    # A nonzero B large enough to move the logits by several units (alpha / rank = 2).
    lora = {t: {"a": p["a"], "b": 0.4 * jax.random.normal(next(keys), p["b"].shape)} for t, p in lora.items()}
    path = gm.write_lora_adapter(tmp_path / "adapter.gguf", hp, spec, lora, dtype="f16")
    # JAX runs the values the file holds (f16-rounded), read back through the reader.
    read_spec, read = gm.read_lora_adapter(path, hp)
    assert read_spec == spec
    for target in spec.targets:
        for part in ("a", "b"):
            assert read[target][part].shape == lora[target][part].shape
            np.testing.assert_allclose(read[target][part], np.asarray(lora[target][part]), rtol=1e-3, atol=1e-4)
    tokens = np.array([model["tokens"]])
    ours = np.asarray(model["run"](model["params"], read, tokens)[0])
    base = np.asarray(model["run"](model["params"], zero_lora(model), tokens)[0])
    ref = llama_logits(model["path"], model["tokens"], lora_path=str(path))
    assert np.abs(ref - base).max() > 3 * MAX_ABS_DIFF  # the adapter changes llama.cpp's output well beyond the tolerance
    assert_close(ours, ref)


def test_lora_spec_refuses_unknown_targets_and_too_many_layers(model):
    from planner import gguf_model as gm

    with pytest.raises(ValueError, match="targets"):
        gm.LoraSpec(targets=("q", "proj"))
    with pytest.raises(ValueError, match="30"):
        gm.lora_start(model["hp"], gm.LoraSpec(n_layers=31))
