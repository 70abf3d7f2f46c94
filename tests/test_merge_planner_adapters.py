"""Merging planner LoRA adapters (planner.gguf_model.merge_loras, train/merge_planner_adapters.py): the merged update
is the weighted sum of the inputs' updates, exactly or SVD-truncated; the file round-trips; bad input exits 2."""

import importlib.util

import numpy as np
import pytest

from planner.gguf_model import LoraSpec, merge_loras


def random_lora(seed: int, rank: int, alpha: float, n_layers: int = 2, shape=(12, 10), targets=("q", "down")):
    rng = np.random.default_rng(seed)
    n_out, n_in = shape
    params = {t: {"a": rng.normal(size=(n_layers, rank, n_in)).astype(np.float32),
                  "b": rng.normal(size=(n_layers, n_out, rank)).astype(np.float32)} for t in targets}  # fmt: skip
    return LoraSpec(rank=rank, alpha=alpha, n_layers=n_layers, targets=targets), params


def update(spec: LoraSpec, params: dict, target: str) -> np.ndarray:
    """The (N, out, in) update the LoRA adds to each adapted layer's weight: (alpha / rank) B A."""
    return spec.alpha / spec.rank * params[target]["b"] @ params[target]["a"]


def test_the_exact_merge_is_the_weighted_sum_of_the_updates():
    one, two = random_lora(0, rank=3, alpha=6.0), random_lora(1, rank=2, alpha=8.0)
    spec, params = merge_loras([one, two], [0.3, 0.7])
    assert (spec.rank, spec.alpha, spec.n_layers, spec.targets) == (5, 5.0, 2, ("q", "down"))
    for target in spec.targets:
        want = 0.3 * update(*one, target) + 0.7 * update(*two, target)
        np.testing.assert_allclose(update(spec, params, target), want, rtol=1e-5, atol=1e-5)


def test_a_truncated_merge_keeps_the_largest_singular_directions():
    one = random_lora(2, rank=4, alpha=4.0)
    spec, params = merge_loras([one, one], [0.5, 0.5], rank=4)  # the sum has rank 4: truncation loses nothing
    assert spec.rank == 4
    np.testing.assert_allclose(update(spec, params, "q"), update(*one, "q"), rtol=1e-4, atol=1e-4)
    two = random_lora(3, rank=4, alpha=4.0)
    spec, params = merge_loras([one, two], [0.5, 0.5], rank=2)
    exact = 0.5 * update(*one, "q") + 0.5 * update(*two, "q")
    u, s, vt = np.linalg.svd(exact, full_matrices=False)
    best = u[:, :, :2] * s[:, None, :2] @ vt[:, :2, :]  # Eckart-Young: the best rank-2 approximation
    np.testing.assert_allclose(update(spec, params, "q"), best, rtol=1e-4, atol=1e-4)


def test_merge_refuses_loras_that_do_not_fit_together():
    one = random_lora(0, rank=2, alpha=2.0)
    with pytest.raises(ValueError, match="different layers"):
        merge_loras([one, random_lora(1, rank=2, alpha=2.0, n_layers=3)], [0.5, 0.5])
    with pytest.raises(ValueError, match="different layers"):
        merge_loras([one, random_lora(1, rank=2, alpha=2.0, targets=("q",))], [0.5, 0.5])
    with pytest.raises(ValueError, match="one weight per LoRA"):
        merge_loras([one, one], [1.0])
    with pytest.raises(ValueError, match="between 1 and 4"):
        merge_loras([one, one], [0.5, 0.5], rank=5)


@pytest.fixture
def embedded_hparams():
    if importlib.util.find_spec("gguf") is None:
        pytest.skip("gguf is not installed (pip install 'jaxgrid-planner[finetune]')")
    from planner import gguf_model as gm
    from planner.models import ModelError, embedded_model_path

    try:
        return gm.read_hparams(gm.open_reader(embedded_model_path()))
    except ModelError as err:
        pytest.skip(str(err))


def test_the_cli_writes_an_adapter_llama_cpp_would_load_with_the_merged_update(tmp_path, embedded_hparams, capsys):
    from planner import gguf_model as gm
    from planner.models import adapter_scene_format
    from train.merge_planner_adapters import main

    hp = embedded_hparams
    shape = (hp.n_head * hp.head_dim, hp.n_embd)  # attn_q: (out, in)
    files = []
    for seed in (0, 1):
        spec, params = random_lora(seed, rank=2, alpha=4.0, n_layers=1, shape=shape, targets=("q",))
        params = {t: {k: v * 0.05 for k, v in p.items()} for t, p in params.items()}
        files.append((gm.write_lora_adapter(tmp_path / f"{seed}.gguf", hp, spec, params, dtype="f32",
                                            scene_format="doors_by_room"), spec, params))  # fmt: skip
    out = tmp_path / "merged.gguf"
    assert main(["--out", str(out), f"{files[0][0]}:0.25", f"{files[1][0]}:0.75"]) == 0
    assert "wrote" in capsys.readouterr().out
    spec, params = gm.read_lora_adapter(out, hp)
    assert spec.rank == 4 and adapter_scene_format(out) == "doors_by_room"
    want = 0.25 * update(files[0][1], files[0][2], "q") + 0.75 * update(files[1][1], files[1][2], "q")
    np.testing.assert_allclose(update(spec, params, "q"), want, atol=2e-4)  # stored as f16


def test_the_cli_names_bad_input_in_one_line_and_exits_2(tmp_path, embedded_hparams, capsys):
    from planner import gguf_model as gm
    from train.merge_planner_adapters import main

    hp = embedded_hparams
    spec, params = random_lora(0, rank=2, alpha=4.0, n_layers=1, shape=(hp.n_head * hp.head_dim, hp.n_embd), targets=("q",))
    plain = gm.write_lora_adapter(tmp_path / "plain.gguf", hp, spec, params, scene_format="text")
    rooms = gm.write_lora_adapter(tmp_path / "rooms.gguf", hp, spec, params, scene_format="doors_by_room")
    text = tmp_path / "notes.gguf"
    text.write_text("not an adapter")
    cases = [([f"{plain}:0.5", f"{tmp_path / 'missing.gguf'}:0.5"], "does not exist"),
             ([f"{plain}:0.5", f"{text}:0.5"], "not a GGUF file"),
             ([f"{plain}:0.5", "none:0.5"], "must name an adapter file"),
             ([f"{plain}:0.5", f"{rooms}"], "FILE:WEIGHT"),
             ([f"{plain}:0.5", f"{rooms}:half"], "FILE:WEIGHT"),
             ([f"{plain}:1"], "at least two"),
             ([f"{plain}:0.5", f"{rooms}:0.5"], "different prompt formats"),
             ([f"{plain}:0.5", f"{plain}:0.5", "--rank", "9"], "between 1 and 4")]  # fmt: skip
    for argv, message in cases:
        assert main(["--out", str(tmp_path / "m.gguf"), *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "m.gguf").exists()


def test_a_q8_0_adapter_is_about_half_the_f16_file_and_reads_back_within_8_bit_rounding(tmp_path, embedded_hparams):
    from planner import gguf_model as gm

    hp = embedded_hparams
    spec, params = random_lora(4, rank=32, alpha=32.0, n_layers=2, shape=(hp.n_head * hp.head_dim, hp.n_embd), targets=("q",))
    f16 = gm.write_lora_adapter(tmp_path / "f16.gguf", hp, spec, params, dtype="f16")
    q8 = gm.write_lora_adapter(tmp_path / "q8.gguf", hp, spec, params, dtype="q8_0")
    assert 0.45 < q8.stat().st_size / f16.stat().st_size < 0.6
    _, back = gm.read_lora_adapter(q8, hp)
    for part in ("a", "b"):  # Q8_0: per block of 32, int8 steps of max|x| / 127
        step = np.abs(params["q"][part]).max() / 127
        np.testing.assert_allclose(back["q"][part], params["q"][part], atol=step)
    with pytest.raises(ValueError, match="multiple of 32"):
        gm.write_lora_adapter(tmp_path / "r16.gguf", hp, LoraSpec(rank=16, alpha=16.0, n_layers=2, targets=("q",)),
                              {"q": {k: v[:, :16] if k == "a" else v[:, :, :16] for k, v in params["q"].items()}}, dtype="q8_0")  # fmt: skip
