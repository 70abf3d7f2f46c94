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
