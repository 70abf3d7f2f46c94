"""The LoRA adapter in the llama.cpp backend: which file `--adapter` resolves to, its errors, and a real load.

The resolution tests need no model; the load test writes a small random adapter with planner/gguf_model.py
and skips without llama-cpp-python, gguf or the embedded model.
"""

import importlib.util

import pytest

from planner import models
from planner.models import ModelError, resolve_adapter
from planner_llama_helpers import embedded_model_or_skip


def test_none_means_the_base_model(tmp_path):
    assert resolve_adapter("none", tmp_path / "m.gguf") is None
    assert resolve_adapter("OFF", tmp_path / "m.gguf") is None


def test_the_default_adapter_goes_only_with_the_embedded_model(tmp_path, monkeypatch):
    other = tmp_path / "other.gguf"
    other.write_bytes(b"GGUF other model")
    packaged = tmp_path / "packaged.gguf"
    packaged.write_bytes(b"GGUF adapter")
    monkeypatch.setattr(models, "PACKAGED_ADAPTER", packaged)
    monkeypatch.setattr(models, "embedded_model_path", lambda: tmp_path / "embedded.gguf")
    assert resolve_adapter(None, other) is None and resolve_adapter("default", other) is None
    assert resolve_adapter(None, tmp_path / "embedded.gguf") == packaged
    monkeypatch.setattr(models, "PACKAGED_ADAPTER", tmp_path / "not-shipped.gguf")
    assert resolve_adapter(None, tmp_path / "embedded.gguf") is None  # no adapter shipped: the base model


def test_an_adapter_path_must_be_a_gguf_file(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        resolve_adapter(tmp_path / "missing.gguf", tmp_path / "m.gguf")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(ModelError, match="not a GGUF file"):
        resolve_adapter(text, tmp_path / "m.gguf")
    good = tmp_path / "a.gguf"
    good.write_bytes(b"GGUF...")
    assert resolve_adapter(str(good), tmp_path / "m.gguf") == good.resolve()


def test_cli_adapter_errors_exit_2_with_one_line(tmp_path, capsys):
    from planner.__main__ import main
    from planner.paper import paper_scenes

    scene = tmp_path / "scene.txt"
    scene.write_text(paper_scenes()[0].text)
    embedded_model_or_skip()
    assert main(["--scene-file", str(scene), "--adapter", str(tmp_path / "missing.gguf"), "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert "missing.gguf" in err and "does not exist" in err and err.count("\n") == 1
    assert main(["--scene-file", str(scene), "--adapter", "none", "--ollama", "http://127.0.0.1:9", "--no-cache"]) == 2
    assert "--adapter is for the llama.cpp backend" in capsys.readouterr().err


@pytest.mark.slow  # loads the embedded model twice and writes an adapter (~15 s)
def test_a_written_adapter_loads_switches_to_the_compact_prompt_and_changes_the_key(tmp_path):
    path = embedded_model_or_skip()
    if importlib.util.find_spec("gguf") is None:
        pytest.skip("gguf is not installed (pip install 'jaxgrid-planner[finetune]')")
    import jax

    from planner import gguf_model as gm
    from planner.decoding import DecodeConfig
    from planner.llama import LlamaConfig, LlamaCppPlanner
    from planner.paper import paper_scenes
    from planner.prompt import COMPACT_SYSTEM

    hp, params = gm.load_gguf(path)
    spec = gm.LoraSpec(rank=2, alpha=2.0, n_layers=1, targets=("q", "v"))
    lora = gm.init_lora(jax.random.key(0), hp, params, spec)
    lora = {t: {"a": p["a"], "b": p["b"] + 0.01} for t, p in lora.items()}
    adapter = gm.write_lora_adapter(tmp_path / "tiny.gguf", hp, spec, lora)
    decode = DecodeConfig(mode="grammar", grammar_steps="valid")
    tuned = LlamaCppPlanner(LlamaConfig(adapter=str(adapter), decoder="choices", decode=decode))
    base = LlamaCppPlanner(LlamaConfig(adapter="none", decoder="choices", decode=decode))
    assert tuned.adapter_path == adapter.resolve() and base.adapter_path is None
    assert tuned.name.startswith("llama.cpp:SmolLM2-135M-Instruct.Q4_1.gguf+tiny.gguf:")
    text = paper_scenes()[12].text
    rendered = tuned.llm.detokenize(tuned.tokens(tuned.prompt(text)), special=True).decode()
    assert COMPACT_SYSTEM in rendered and "worked" not in rendered and len(tuned.tokens(tuned.prompt(text))) < 200
    assert len(base.tokens(base.prompt(text))) > 1000  # the few-shot prompt
    assert tuned.cache_key(text) != base.cache_key(text)
    result = tuned.plan(text)
    assert result.ok and result.steps[-1] == "go to goal"


@pytest.mark.slow  # loads the embedded model once and writes an adapter (~10 s)
@pytest.mark.parametrize("decoder", ["choices", "gbnf"])
def test_an_adapter_that_writes_a_reach_line_is_decoded_with_one(tmp_path, decoder):
    """The adapter's metadata says it writes a reach line (planner/reach.py): both decoders let it write one,
    spelled from the scene's rooms, before a plan of the language; the base model's answers have none."""
    path = embedded_model_or_skip()
    pytest.importorskip("gguf")
    import jax

    from planner import gguf_model as gm
    from planner.decoding import DecodeConfig
    from planner.llama import LlamaConfig, LlamaCppPlanner
    from planner.models import PACKAGED_ADAPTER, adapter_answer_format
    from planner.paper import paper_scenes
    from planner.reach import format_reach, read_reach
    from planner.scene_io import parse_scene

    hp, params = gm.load_gguf(path)
    spec = gm.LoraSpec(rank=2, alpha=2.0, n_layers=1, targets=("q", "v"))
    lora = gm.init_lora(jax.random.key(0), hp, params, spec)
    adapter = gm.write_lora_adapter(tmp_path / "reach.gguf", hp, spec, lora, answer_format="reach")
    assert adapter_answer_format(adapter) == "reach" and adapter_answer_format(PACKAGED_ADAPTER) in ("plan", "reach")
    planner = LlamaCppPlanner(LlamaConfig(adapter=str(adapter), decoder=decoder,
                                          decode=DecodeConfig(mode="grammar", grammar_steps="valid")))  # fmt: skip
    assert planner.answer_format == "reach"
    for scene in paper_scenes()[8:15:3]:
        result = planner.plan(scene.text)
        rooms = read_reach(result.raw_text)
        assert rooms and len(set(rooms)) == len(rooms) and set(rooms) <= set(parse_scene(scene.text).rooms)
        assert result.raw_text.startswith(format_reach(rooms) + "\n1. ") and result.ok


def test_a_gguf_reader_is_shared_until_its_file_changes(tmp_path):
    gguf = pytest.importorskip("gguf")
    import os

    import numpy as np

    from planner.gguf_model import open_reader

    def write(value: int):  # written beside, then moved over: a new file where the path was
        tmp = tmp_path / "next.gguf"
        writer = gguf.GGUFWriter(str(tmp), "llama")
        writer.add_uint32("test.value", value)
        writer.add_tensor("t", np.full(4, value, np.float32))
        for part in (writer.write_header_to_file, writer.write_kv_data_to_file, writer.write_tensors_to_file):
            part()
        writer.close()
        os.replace(tmp, tmp_path / "m.gguf")

    write(1)
    first = open_reader(tmp_path / "m.gguf")
    assert open_reader(str(tmp_path / "m.gguf")) is first  # the same file by another spelling: parsed once
    write(2)
    second = open_reader(tmp_path / "m.gguf")
    assert second is not first and int(second.fields["test.value"].contents()) == 2
    assert not second.tensors[0].data.flags.writeable  # what is shared cannot be changed by one caller


@pytest.mark.slow  # loads the embedded model and writes two adapters (~10 s)
def test_an_adapters_scene_format_is_the_prompt_it_gets(tmp_path):
    """The adapter's metadata says how its prompt writes the scene: an adapter written before the key existed gets
    the text as it is, a doors_by_room one the reformatted scene, an unknown format a clear error."""
    path = embedded_model_or_skip()
    gguf = pytest.importorskip("gguf")
    import jax
    import numpy as np

    from planner import gguf_model as gm
    from planner.llama import LlamaConfig, LlamaCppPlanner
    from planner.models import PACKAGED_ADAPTER, adapter_scene_format
    from planner.paper import paper_scenes
    from planner.prompt import SCENE_FORMATS, compact_messages

    hp = gm.read_hparams(gm.open_reader(path))
    spec = gm.LoraSpec(rank=2, alpha=2.0, n_layers=1, targets=("q",))
    shapes = {"layers": {"q": jax.ShapeDtypeStruct((hp.n_layer, hp.n_embd, hp.n_embd), "float32")}}
    lora = gm.init_lora(jax.random.key(0), hp, shapes, spec)
    rooms = gm.write_lora_adapter(tmp_path / "rooms.gguf", hp, spec, lora, scene_format="doors_by_room")
    assert adapter_scene_format(rooms) == "doors_by_room" and adapter_scene_format(PACKAGED_ADAPTER) in SCENE_FORMATS
    legacy = tmp_path / "legacy.gguf"  # an adapter written before the key existed: the text as it is
    writer = gguf.GGUFWriter(str(legacy), hp.arch)
    writer.add_tensor("t", np.zeros(4, np.float32))
    for part in (writer.write_header_to_file, writer.write_kv_data_to_file, writer.write_tensors_to_file):
        part()
    writer.close()
    assert adapter_scene_format(legacy) == "text"
    text = paper_scenes()[14].text
    planner = LlamaCppPlanner(LlamaConfig(adapter=str(rooms)))
    assert planner.scene_format == "doors_by_room" and planner.prompt(text) == compact_messages(text, "doors_by_room")
    bogus = gm.write_lora_adapter(tmp_path / "bogus.gguf", hp, spec, lora, scene_format="pictures")
    with pytest.raises(ModelError, match="unknown scene format 'pictures'"):
        LlamaCppPlanner(LlamaConfig(adapter=str(bogus)))


@pytest.mark.slow  # compiles the generator and plans 40 scenes with the embedded model (~40 s)
def test_the_committed_adapter_plans_multi_step_scenes_by_itself():
    """The headline of planner/README.md: under a grammar that only spells (`present`), with no repair and no fallback,
    the committed adapter's first plan is valid and shortest on the benchmark's held-out generated scenes, the
    multi-step ones included (the base model answers "go to goal" on every one of those)."""
    embedded_model_or_skip()
    from benchmarks.planner import generated_cases
    from planner.decoding import DecodeConfig
    from planner.llama import LlamaConfig, LlamaCppPlanner
    from planner.models import PACKAGED_ADAPTER
    from planner.verify import verify

    planner = LlamaCppPlanner(LlamaConfig(adapter="default", decoder="choices"))
    planner = planner.with_decode(DecodeConfig(mode="grammar", grammar_steps="present", repairs=0))
    assert planner.adapter_path == PACKAGED_ADAPTER and planner.config.decoder == "choices"
    right = {True: 0, False: 0}
    scenes = {True: 0, False: 0}
    for case in generated_cases(40, 0):
        result = planner.plan(case.text)
        one_step = len(case.reference) == 1
        scenes[one_step] += 1
        ok = result.path == "llm_first_try" and verify(result.steps, case.truth).ok
        right[one_step] += ok and len(result.steps) == len(case.reference)
    assert scenes[False] >= 8  # the first 40 scenes hold multi-step ones to judge
    assert right[True] >= scenes[True] - 1 and right[False] >= scenes[False] - 1, (right, scenes)


@pytest.mark.slow  # loads the embedded model and plans 15 scenes (~15 s)
def test_the_committed_adapter_plans_every_paper_scene_by_itself():
    """planner/README.md's paper-scene claim: with `present`, no repair and no fallback, the committed adapter's first
    plan is valid on all 15 paper scenes and is the expected plan on each of the three multi-step ones (two locked doors
    in the robot's room, one of them leading away from the goal; multi_6 needs two doors in a row)."""
    embedded_model_or_skip()
    from planner.decoding import DecodeConfig
    from planner.llama import LlamaConfig, LlamaCppPlanner
    from planner.paper import paper_scenes
    from planner.scene_io import parse_scene
    from planner.verify import verify

    planner = LlamaCppPlanner(LlamaConfig(adapter="default", decoder="choices"))
    planner = planner.with_decode(DecodeConfig(mode="grammar", grammar_steps="present", repairs=0))
    for paper in paper_scenes():
        result = planner.plan(paper.text)
        assert result.path == "llm_first_try" and verify(result.steps, parse_scene(paper.text)).ok, (paper.id, result.steps)
        if len(paper.expected) > 1:
            assert tuple(result.steps) == tuple(paper.expected), (paper.id, result.steps)
