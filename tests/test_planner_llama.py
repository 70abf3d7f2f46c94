"""The llama.cpp backend with the embedded model: grammar plans parse, plans repeat, errors are clear.

Skipped (with the reason) when llama-cpp-python or the embedded model is not installed.
Generations are few and short: the embedded model is 135M parameters.
"""

import pytest

from planner.base import parse_plan
from planner.cache import PlanCache
from planner.decoding import DecodeConfig
from planner.grammar import GrammarError, allowed_steps
from planner.models import ModelError, resolve_model
from planner.paper import paper_scenes
from planner.scene_io import SceneParseError, parse_scene
from planner.verify import verify
from planner_llama_helpers import embedded_model_or_skip

PAPER = {p.id: p for p in paper_scenes()}


@pytest.fixture(scope="module")
def planner():
    embedded_model_or_skip()
    from planner.llama import LlamaConfig, LlamaCppPlanner

    planner = LlamaCppPlanner(LlamaConfig(decode=DecodeConfig(mode="grammar", grammar_steps="present", max_steps=4)))
    planner.warm_up()
    return planner


@pytest.mark.slow  # loads and runs the embedded model
def test_grammar_plans_always_parse_and_name_only_scene_objects(planner):
    for scene_id in ("multi_2", "pkp_1", "multi_4"):
        text = PAPER[scene_id].text
        result = planner.plan(text)
        assert result.ok and result.path == "llm_first_try" and result.attempts == 1
        assert parse_plan(result.raw_text) == result.steps
        scene = parse_scene(text)
        assert result.steps[-1] == scene.mission and len(result.steps) <= 4
        assert set(result.steps[:-1]) <= set(allowed_steps(scene, "present"))
        assert result.tokens_generated > 0 and result.latency_s > 0


@pytest.mark.slow  # loads and runs the embedded model
def test_same_plan_twice_even_after_other_scenes(planner):
    text = PAPER["multi_4"].text
    first = planner.plan(text)
    planner.plan(PAPER["gto_1"].text)  # a different scene in between must not change the next answer
    second = planner.plan(text.lower())
    assert first.raw_text == second.raw_text and first.steps == second.steps


@pytest.mark.slow  # loads and runs the embedded model
def test_valid_grammar_in_verified_mode_solves_paper_scenes(planner):
    verified = planner.with_decode(DecodeConfig(mode="verified", grammar_steps="valid"))
    for scene_id in ("multi_2", "multi_4"):
        result = verified.plan(PAPER[scene_id].text)
        assert verify(result.steps, PAPER[scene_id].text).ok
        assert result.path in ("llm_first_try", "repaired", "fallback")


@pytest.mark.slow  # loads and runs the embedded model
def test_verified_mode_falls_back_or_fails_as_configured(planner):
    """A 4-line grammar cannot hold multi_6's 6-step plan, so every attempt is invalid."""
    text = PAPER["multi_6"].text
    loose = planner.with_decode(DecodeConfig(mode="verified", grammar_steps="present", max_steps=4, repairs=1))
    result = loose.plan(text)
    assert result.path == "fallback" and result.steps == PAPER["multi_6"].expected
    assert result.attempts == 2 and len(result.failures) == 2 and result.tokens_generated > 0
    strict = planner.with_decode(DecodeConfig(mode="verified", grammar_steps="present", max_steps=4, repairs=0, fallback=False))
    failed = strict.plan(text)
    assert failed.path == "failed" and failed.steps is None and "no valid plan" in failed.error
    assert failed.attempts == 1 and failed.raw_text


@pytest.mark.slow  # loads and runs the embedded model
def test_free_mode_returns_a_result_not_an_exception(planner):
    free = planner.with_decode(DecodeConfig(mode="free"))
    result = free.plan(PAPER["gtg_0"].text)
    assert result.path == "llm_first_try" and result.attempts == 1
    assert result.ok or (result.failures == ("parse_error",) and result.error)


@pytest.mark.slow  # loads and runs the embedded model
def test_plan_cache_hits_and_keys(planner, tmp_path):
    cached = planner.with_decode(planner.config.decode)
    cached.cache = PlanCache(tmp_path)
    text = PAPER["multi_2"].text
    first = cached.plan(text)
    second = cached.plan(text.lower())
    assert not first.cached and second.cached and second.steps == first.steps and second.raw_text == first.raw_text
    assert len(list(tmp_path.rglob("*.json"))) == 1
    other_mode = cached.with_decode(DecodeConfig(mode="grammar", grammar_steps="useful", max_steps=4))
    assert other_mode.cache_key(text) != cached.cache_key(text)
    assert cached.cache_key(PAPER["multi_4"].text) != cached.cache_key(text)


@pytest.mark.slow  # loads and runs the embedded model
def test_grammar_is_checked_by_llama_before_sampling(planner):
    with pytest.raises(GrammarError):
        planner.check_grammar('root ::= undefined-rule\n')
    planner.check_grammar('root ::= "1. " "go to goal"\n')


@pytest.mark.slow  # loads and runs the embedded model
def test_malformed_scene_is_a_clear_error(planner):
    with pytest.raises(SceneParseError, match="line 2"):
        planner.plan("The scene contains:\nSix rooms.\nMission: go to goal")


def test_bad_model_paths_are_clear_errors(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        resolve_model(tmp_path / "missing.gguf")
    with pytest.raises(ModelError, match="not a file"):
        resolve_model(tmp_path)
    not_gguf = tmp_path / "model.gguf"
    not_gguf.write_bytes(b"PK\x03\x04 a zip, not a model")
    with pytest.raises(ModelError, match="not a GGUF file"):
        resolve_model(not_gguf)


def test_truncated_gguf_fails_to_load_without_crashing(tmp_path):
    embedded_model_or_skip()
    from planner.llama import LlamaConfig, LlamaCppPlanner

    broken = tmp_path / "broken.gguf"
    broken.write_bytes(b"GGUF" + b"\x00" * 64)
    with pytest.raises(ModelError, match="cannot load"):
        LlamaCppPlanner(LlamaConfig(model=str(broken)))


@pytest.fixture(scope="module")
def choices(planner):
    from dataclasses import replace

    other = planner.with_decode(DecodeConfig(mode="grammar", grammar_steps="useful", max_steps=4))
    other.config = replace(other.config, decoder="choices")
    return other


@pytest.mark.slow  # loads and runs the embedded model
def test_choices_decoder_writes_plans_of_the_language(choices):
    from planner.grammar import plan_language

    for scene_id in ("multi_2", "multi_4", "pkp_1"):
        text = PAPER[scene_id].text
        result = choices.plan(text)
        language = plan_language(parse_scene(text), max_steps=4, steps="useful")
        assert result.ok and result.steps in language.plans()
        assert parse_plan(result.raw_text) == result.steps and result.llm_decisions >= 1
        assert choices.plan(text).raw_text == result.raw_text  # greedy: the same answer again


@pytest.mark.slow  # loads and runs the embedded model
def test_choices_decoder_runs_no_model_for_a_forced_plan(choices):
    """With the 'valid' language a scene whose mission is reachable at once has one plan: no decision, no model time."""
    from dataclasses import replace

    forced = choices.with_decode(DecodeConfig(mode="grammar", grammar_steps="valid"))
    forced.config = replace(forced.config, decoder="choices")
    forced.warm_up()
    result = forced.plan(PAPER["multi_5"].text)
    assert result.steps == ("go to goal",) and result.llm_decisions == 0
    assert forced.llm.n_tokens == len(forced._prefix)  # nothing was evaluated past the warm prefix
