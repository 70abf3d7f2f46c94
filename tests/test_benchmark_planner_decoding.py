"""benchmarks/planner_decoding.py: the likeliest-answer search is exact, recolouring keeps plans, the script runs."""

from __future__ import annotations

import itertools
import json
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from planner_llama_helpers import embedded_model_or_skip

from benchmarks import planner_decoding as pd
from planner.paper import paper_scenes
from planner.scene_io import parse_scene
from planner.symbolic import shortest_plan
from planner.verify import verify

VOCAB = 5


def _graph(tries):
    """A choice graph of len(tries) states: state i offers tries[i]'s token strings, the last state ends the answer."""
    def options(state):
        nxt = state + 1 if state + 1 < len(tries) else None
        return {option: (f"<{state}:{'.'.join(map(str, option))}>", nxt) for option in tries[state]}

    return options


def _model(seed):
    """A fake language model: a fixed log-softmax per answer prefix, drawn from the prefix and `seed`."""
    calls = []

    def next_logprobs(tokens):
        calls.append(tokens)
        logits = np.random.default_rng(abs(hash((seed, tokens))) % 2**32).normal(0, 2, VOCAB)
        return logits - np.log(np.exp(logits).sum())

    return next_logprobs, calls


def _prefix_free(strings):
    return not any(a != b and b[: len(a)] == a for a in strings for b in strings)


token_strings = st.lists(st.tuples(*[st.integers(0, VOCAB - 1)] * 3).map(lambda t: t[: 1 + t[0] % 3]), min_size=1,
                         max_size=5, unique=True).filter(_prefix_free)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(tries=st.lists(token_strings, min_size=1, max_size=3), seed=st.integers(0, 10**6))
def test_the_search_finds_the_answer_with_the_highest_summed_logprob(tries, seed):
    options = _graph(tries)
    next_logprobs, _ = _model(seed)
    scores = {}
    for walk in itertools.product(*tries):  # every answer, scored token by token
        tokens = tuple(t for option in walk for t in option)
        text = "".join(options(i)[option][0] for i, option in enumerate(walk))
        scores[text] = sum(next_logprobs(tokens[:i])[tokens[i]] for i in range(len(tokens)))
    text, score, _ = pd.likeliest(0, options, next_logprobs)
    assert score == pytest.approx(max(scores.values())) and scores[text] == pytest.approx(score)


def test_the_search_asks_the_model_only_where_a_choice_or_a_score_needs_it():
    options = _graph([[(1, 2, 3)], [(4,), (0, 1)]])
    next_logprobs, calls = _model(0)
    assert pd.likeliest(0, options, next_logprobs) is not None
    assert calls[:3] == [(), (1,), (1, 2)]  # the forced string is scored token by token
    assert pd.likeliest(0, options, _model(0)[0], max_expansions=2) is None  # out of calls: no answer


def test_options_that_are_not_prefix_free_are_refused():
    with pytest.raises(ValueError, match="prefix-free"):
        pd.likeliest(0, _graph([[(1,), (1, 2)]]), _model(0)[0])


def test_a_recoloured_scene_has_the_recoloured_shortest_plan():
    rng = random.Random(0)
    for paper in paper_scenes():
        scene = parse_scene(paper.text)
        plan = shortest_plan(scene)
        for mapping in pd.colour_permutations(3, rng)[1:]:
            copy = pd.recoloured(scene, mapping)
            assert copy != scene or all(k == v for k, v in mapping.items())
            other = shortest_plan(copy)
            assert (plan is None) == (other is None)
            if plan is not None:
                mapped = tuple(pd.recolour(step, mapping) for step in plan)
                assert verify(mapped, copy).ok and len(other) == len(plan)
                inverse = {v: k for k, v in mapping.items()}
                assert pd.recoloured(copy, inverse) == scene


def test_the_vote_takes_the_commonest_plan_and_ties_go_to_the_first():
    a, b = ("go to goal",), ("pick up red key", "go to goal")
    assert pd.majority([a, b, b]) == b
    assert pd.majority([b, a, None, a, b]) == b
    assert pd.majority([None]) is None


@pytest.mark.slow  # the embedded model on 3 scenes, three decodings (~15 s)
def test_the_script_prints_and_writes_its_rows(tmp_path, capsys):
    embedded_model_or_skip()
    out = tmp_path / "rows.json"
    assert pd.main(["--scenes", "3", "--votes", "2", "--json", str(out)]) == 0
    records = json.loads(out.read_text())
    assert [r["decoding"] for r in records] == ["greedy", "likeliest", "vote 2"]
    assert all(r["scenes"] == 3 and 0 <= r["first_try_shortest"] <= 3 for r in records)
    assert "likeliest" in capsys.readouterr().out


def test_bad_arguments_exit_2(capsys):
    assert pd.main(["--scenes", "0"]) == 2
    assert "--scenes" in capsys.readouterr().err
