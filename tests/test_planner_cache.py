"""The plan cache: keys change with every input that can change a plan; entries survive processes and corruption."""

import dataclasses

import pytest

from planner.base import PlanResult
from planner.cache import PlanCache, default_cache_dir, plan_key

BASE = dict(canonical_scene="The scene contains:\n...", mission="go to goal", model_sha256="ab" * 32,
            prompt_version="p1", grammar='root ::= "1. " mission\n', params={"temperature": 0.0, "mode": "verified"})


def key(**changes):
    args = dict(BASE, **changes)
    return plan_key(args["canonical_scene"], args["mission"], args["model_sha256"], args["prompt_version"],
                    args["grammar"], args["params"])


@pytest.mark.parametrize(
    "change",
    [
        {"canonical_scene": "The scene contains:\n.."},
        {"mission": "go to red key"},
        {"model_sha256": "cd" * 32},
        {"prompt_version": "p2"},
        {"grammar": None},
        {"params": {"temperature": 0.5, "mode": "verified"}},
    ],
)
def test_every_input_changes_the_key(change):
    assert key(**change) != key()


def test_key_ignores_param_order():
    assert key(params={"mode": "verified", "temperature": 0.0}) == key()


def test_round_trip_and_corruption(tmp_path):
    cache = PlanCache(tmp_path)
    result = PlanResult(("go to goal",), "1. go to goal", "llm_first_try", 0.5, attempts=1, tokens_generated=5,
                        failures=("not_shortest",), llm_decisions=2)
    k = key()
    assert cache.get(k) is None
    cache.put(k, result)
    hit = PlanCache(tmp_path).get(k)  # a new instance (another process) reads it back
    assert hit == dataclasses.replace(result, cached=True)
    path = next(tmp_path.rglob("*.json"))
    path.write_text("{not json")
    assert cache.get(k) is None
    assert not list(tmp_path.rglob("*.tmp"))


def test_default_directory_respects_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXGRID_PLANNER_CACHE", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x"
    monkeypatch.delenv("JAXGRID_PLANNER_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "jaxgrid-planner" / "plans"


QWEN3_LIKE = (
    "{%- for message in messages %}{{- '<|im_start|>' + message.role + '\\n' + message.content + '<|im_end|>\\n' }}"
    "{%- endfor %}{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}"
    "{%- if enable_thinking is defined and enable_thinking is false %}{{- '<think>\\n\\n</think>\\n\\n' }}{%- endif %}"
    "{%- endif %}"
)


def test_chat_rendering_turns_qwen3_thinking_off():
    pytest.importorskip("jinja2")
    from planner.llama import render_chat

    messages = [{"role": "system", "content": "rules"}, {"role": "user", "content": "scene"}]
    off = render_chat(QWEN3_LIKE, messages, True, thinking=False, bos="", eos="")
    on = render_chat(QWEN3_LIKE, messages, True, thinking=True, bos="", eos="")
    assert off == "<|im_start|>system\nrules<|im_end|>\n<|im_start|>user\nscene<|im_end|>\n<|im_start|>assistant\n<think>\n\n</think>\n\n"
    assert on == off[: -len("<think>\n\n</think>\n\n")]


# --- the key the llama.cpp planner really uses ----------------------------------------------------

# sha256 of every prompt text the model can see (system prompt, worked examples, back-prompts), per
# PROMPT_VERSION. A prompt edit fails this test until PROMPT_VERSION is bumped, so a cached plan from the old
# prompt is never served for the new one; then add the new version's hash here.
PROMPT_SHA256 = {"p1": "5339a70639053b1820db3b1af5fe6974790e52007f79fc1076dd336d5818b61e"}

# One other valid value for every LlamaConfig / DecodeConfig field; a new field fails the coverage check below
# until it is listed here (in the key) or in NOT_IN_KEY (with the reason it cannot change a plan).
OTHER_LLAMA = dict(n_ctx=2048, seed=1, temperature=0.7, max_tokens=100, thinking=True, decoder="choices")
OTHER_DECODE = dict(mode="grammar", grammar_steps="useful", max_steps=6, repairs=0, fallback=False, shortest=False)
NOT_IN_KEY = dict(model="enters by its file's hash", adapter="enters by its file's hash", n_threads="speed only",
                  n_batch="speed only", decode="its fields")  # fmt: skip

SCENE = (
    "The scene contains:\nTwo rooms. Left and right.\nThere is a locked red door between the rooms\n"
    "Left room contains:\n- goal\nRight room contains:\n- robot\n- red key\nMission: go to goal"
)


def offline_planner(model_file, config=None):
    """A LlamaCppPlanner with no model loaded: cache_key reads only its config and its model file."""
    from planner.llama import LlamaConfig, LlamaCppPlanner

    planner = object.__new__(LlamaCppPlanner)
    planner.config, planner.model_path, planner._model_sha = config or LlamaConfig(), model_file, None
    return planner


@pytest.fixture
def model_file(tmp_path):
    path = tmp_path / "model.gguf"
    path.write_bytes(b"GGUF fake weights")
    return path


def test_every_config_field_is_in_the_key_or_named_as_not(model_file):
    from planner.decoding import DecodeConfig
    from planner.llama import LlamaConfig

    assert {f.name for f in dataclasses.fields(LlamaConfig)} == set(OTHER_LLAMA) | set(NOT_IN_KEY)
    assert {f.name for f in dataclasses.fields(DecodeConfig)} == set(OTHER_DECODE)
    base = offline_planner(model_file).cache_key(SCENE)
    for name, value in OTHER_LLAMA.items():
        assert offline_planner(model_file, LlamaConfig(**{name: value})).cache_key(SCENE) != base, name
    for name, value in OTHER_DECODE.items():
        config = LlamaConfig(decode=DecodeConfig(**{name: value}))
        assert offline_planner(model_file, config).cache_key(SCENE) != base, f"decode.{name}"
    for name in ("n_threads", "n_batch"):
        assert offline_planner(model_file, LlamaConfig(**{name: 3})).cache_key(SCENE) == base, name


def test_the_model_enters_the_key_by_its_contents(model_file, tmp_path):
    base = offline_planner(model_file).cache_key(SCENE)
    same_bytes = tmp_path / "renamed.gguf"
    same_bytes.write_bytes(model_file.read_bytes())
    other = tmp_path / "other.gguf"
    other.write_bytes(b"GGUF other weights")
    assert offline_planner(same_bytes).cache_key(SCENE) == base
    assert offline_planner(other).cache_key(SCENE) != base


def test_the_adapter_enters_the_key_by_its_contents_with_the_compact_prompts_version(model_file, tmp_path):
    from pathlib import Path

    base = offline_planner(model_file)
    adapter = tmp_path / "a.gguf"
    adapter.write_bytes(b"GGUF adapter one")
    with_adapter = offline_planner(model_file)
    with_adapter.adapter_path = adapter
    renamed = tmp_path / "b.gguf"
    renamed.write_bytes(adapter.read_bytes())
    same = offline_planner(model_file)
    same.adapter_path = renamed
    other = offline_planner(model_file)
    other.adapter_path = Path(tmp_path / "c.gguf")
    other.adapter_path.write_bytes(b"GGUF adapter two")
    assert with_adapter.cache_key(SCENE) != base.cache_key(SCENE)
    assert same.cache_key(SCENE) == with_adapter.cache_key(SCENE)
    assert other.cache_key(SCENE) != with_adapter.cache_key(SCENE)


def test_the_scene_enters_the_key_canonically(model_file):
    planner = offline_planner(model_file)
    assert planner.cache_key(SCENE.lower()) == planner.cache_key(SCENE)
    assert planner.cache_key(SCENE.replace("go to goal", "pick up red key")) != planner.cache_key(SCENE)


def prompt_sha256() -> str:
    import hashlib
    import json

    from planner.prompt import plan_messages, repair_message, shorter_message
    from planner.verify import verify

    texts = dict(chat=plan_messages(SCENE), repair=repair_message(verify(["go to goal"], SCENE)),
                 shorter=shorter_message(5, 3))  # fmt: skip
    return hashlib.sha256(json.dumps(texts, sort_keys=True).encode()).hexdigest()


COMPACT_PROMPT_SHA256 = {"c1": "aef3c14ca60cf4145d432caeea892a63a6b5bbd655b2aaf4875818f0326c0ced"}


def compact_prompt_sha256() -> str:
    import hashlib
    import json

    from planner.prompt import compact_messages

    return hashlib.sha256(json.dumps(compact_messages(SCENE), sort_keys=True).encode()).hexdigest()


def test_a_compact_prompt_change_bumps_its_version():
    """The committed adapter was trained on this prompt: a change needs a new version (and a retrained adapter)."""
    from planner.prompt import COMPACT_PROMPT_VERSION

    assert compact_prompt_sha256() == COMPACT_PROMPT_SHA256.get(COMPACT_PROMPT_VERSION), (
        f"the compact prompt changed under {COMPACT_PROMPT_VERSION!r}: bump COMPACT_PROMPT_VERSION, retrain the "
        f"adapter (train/finetune_planner.py), and pin {compact_prompt_sha256()}"
    )


def test_a_prompt_change_bumps_the_prompt_version():
    from planner.prompt import PROMPT_VERSION

    assert PROMPT_VERSION in PROMPT_SHA256, f"PROMPT_VERSION {PROMPT_VERSION!r} has no pinned hash: add {prompt_sha256()}"
    assert prompt_sha256() == PROMPT_SHA256[PROMPT_VERSION], (
        f"the prompt text changed under PROMPT_VERSION {PROMPT_VERSION!r}: bump it (planner/prompt.py) so old cached "
        f"plans are not served, and pin the new hash {prompt_sha256()}"
    )
