"""Every generated grammar follows the safe template and is accepted by llama.cpp (checked in a subprocess)."""

import json
import subprocess
import sys
import textwrap

import pytest

from jaxgrid.scene import Scene
from planner.abstract import Reason, apply, initial_state, world_of
from planner.grammar import STEP_SETS, GrammarError, allowed_steps, check_grammar, plan_grammar
from planner.paper import paper_scenes
from planner.scene_io import parse_scene
from planner.symbolic import shortest_plan
from planner_llama_helpers import embedded_model_or_skip
from planner_strategies import random_scenes

SCENES = [parse_scene(p.text) for p in paper_scenes()] + random_scenes(150, seed=1) + [
    Scene(("only",), (), {"only": ()}, "only", "go to goal"),  # nothing to choose: the grammar is the mission alone
    Scene(("only",), (), {"only": ("goal",)}, "only", "go to goal"),
]


def all_grammars():
    from planner.grammar import plan_language, to_gbnf

    plain = [plan_grammar(s, max_steps=m, steps=k) for s in SCENES for k in STEP_SETS for m in (1, 3, 10)]
    return plain + [to_gbnf(plan_language(s, max_steps=3, steps=k), reach=True) for s in SCENES[:40] for k in STEP_SETS]


def test_grammars_follow_the_template():
    for grammar in all_grammars():
        check_grammar(grammar)  # plan_grammar already checks; this documents the invariant
        assert grammar.startswith("root ::= ") and grammar.endswith("\n")


@pytest.mark.parametrize(
    "bad, phrase",
    [
        ('root ::= foo\n', "undefined"),
        ('root ::= "1. " (mission\nmission ::= "go to goal"\n', "unbalanced"),
        ('root ::= "1. " mission)\nmission ::= "go to goal"\n', "unbalanced"),
        ('root ::= "1. " ( | mission)\nmission ::= "go to goal"\n', "empty alternative"),
        ('root ::= "1. " (mission | )\nmission ::= "go to goal"\n', "empty alternative"),
        ('root ::= \n', "not 'name ::= body'"),
        ('root ::= "rm -rf"\n', "outside the template"),
        ('root ::= "fly to the moon"\n', "not a vocabulary subtask"),
        ('root ::= "reach: " "the kitchen"\n', "not a vocabulary subtask or a room name"),
        ('root ::= "reach, "\n', "outside the template"),
        ('root ::= "1. " mission*\nmission ::= "go to goal"\n', "characters outside"),
        ('root ::= "1. " step\nstep ::= "go to goal" step\n', "refers back"),
        ('root ::= "1. " step\nstep ::= root\n', "refers back"),
        ('mission ::= "go to goal"\nroot ::= mission\n', "first rule must be root"),
        ('root ::= "1. " mission\nmission ::= "go to goal"\nmission ::= "go to goal"\n', "defined twice"),
        ('root ::= [a-z]\n', "characters outside"),
    ],
)
def test_check_grammar_rejects_anything_off_template(bad, phrase):
    with pytest.raises(GrammarError, match=phrase):
        check_grammar(bad)


def _sentences(grammar: str):
    """Every sentence of a template grammar (a small brute-force expander, for tests only)."""
    import re

    rules = {}
    for line in grammar.splitlines():
        name, body = line.split(" ::= ", 1)
        rules[name] = re.findall(r'"[^"]*"|[a-z][a-z0-9-]*|[()|]', body)

    def expand_seq(tokens, pos):
        # returns (list of strings, new pos) for alternatives until ')' or end
        alternatives, current = [], [""]
        while pos < len(tokens) and tokens[pos] != ")":
            tok = tokens[pos]
            if tok == "|":
                alternatives += current
                current = [""]
                pos += 1
                continue
            if tok == "(":
                inner, pos = expand_seq(tokens, pos + 1)
                parts = inner
            elif tok.startswith('"'):
                parts = [tok[1:-1].replace("\\n", "\n")]
            else:
                parts, _ = expand_seq(rules[tok], 0)
            current = [c + p for c in current for p in parts]
            pos += 1
        return alternatives + current, pos

    return expand_seq(rules["root"], 0)[0]


@pytest.mark.parametrize("steps", STEP_SETS)
def test_sentences_are_numbered_plans_ending_with_the_mission(steps):
    from planner.base import parse_plan

    for scene in SCENES[:30]:
        allowed = set(allowed_steps(scene, "present"))
        for sentence in _sentences(plan_grammar(scene, max_steps=3, steps=steps)):
            plan = parse_plan(sentence)
            assert sentence == "\n".join(f"{i}. {s}" for i, s in enumerate(plan, 1))
            assert plan[-1] == scene.mission and len(plan) <= 3
            assert all(step in allowed for step in plan[:-1])


def test_valid_grammar_holds_only_valid_plans_and_the_shortest():
    from planner.base import parse_plan
    from planner.verify import verify

    for scene in SCENES:
        sentences = _sentences(plan_grammar(scene, max_steps=6, steps="valid"))
        plans = [parse_plan(s) for s in sentences]
        best = shortest_plan(scene)
        if best is None:
            assert plans == [(scene.mission,)]
            continue
        assert all(verify(p, scene).ok for p in plans)
        if len(best) <= 6:
            assert best in plans
        # once the mission is achievable it is forced: no plan continues past a point where it could end
        world = world_of(scene)
        for plan in plans:
            state = initial_state(world)
            for step in plan[:-1]:
                assert isinstance(apply(world, state, scene.mission), Reason)
                state = apply(world, state, step)


ACCEPT = textwrap.dedent(
    """
    import json, sys
    import llama_cpp
    model = llama_cpp.Llama(model_path=sys.argv[1], vocab_only=True, verbose=False)
    grammars = json.load(sys.stdin)
    bad = []
    for i, text in enumerate(grammars):
        sampler = llama_cpp.llama_sampler_init_grammar(model._model.vocab, text.encode(), b"root")
        if not sampler:
            bad.append(i)
        else:
            llama_cpp.llama_sampler_free(sampler)
    print(json.dumps({"n": len(grammars), "rejected": bad}))
    """
)


def test_llama_cpp_accepts_every_generated_grammar():
    """In a subprocess: a crash there fails this test instead of killing pytest."""
    model = embedded_model_or_skip()
    grammars = all_grammars()
    proc = subprocess.run(
        [sys.executable, "-c", ACCEPT, str(model)], input=json.dumps(grammars), capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, f"llama.cpp subprocess died (rc {proc.returncode}): {proc.stderr[-2000:]}"
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report == {"n": len(grammars), "rejected": []}


@pytest.mark.parametrize("steps", STEP_SETS)
def test_gbnf_text_and_language_hold_the_same_plans(steps):
    """The GBNF decoder and the choices decoder constrain to exactly the same set of plans."""
    from planner.base import parse_plan
    from planner.grammar import plan_language, to_gbnf

    for scene in SCENES[:30]:
        language = plan_language(scene, max_steps=3, steps=steps)
        assert sorted(parse_plan(s) for s in _sentences(to_gbnf(language))) == sorted(language.plans())


@pytest.mark.parametrize("steps", STEP_SETS)
def test_a_reach_grammar_spells_any_distinct_rooms_then_the_plan_language(steps):
    """With `reach`, a sentence is "reach: " + distinct scene rooms joined by ", " (any order, at least one) +
    a newline + a plan of the same language: the grammar spells the line, the model decides it."""
    import itertools

    from planner.base import parse_plan
    from planner.grammar import plan_language, to_gbnf
    from planner.reach import format_reach, read_reach

    for scene in [s for s in SCENES if len(s.rooms) in (1, 3, 4)][:12]:
        language = plan_language(scene, max_steps=2, steps=steps)
        heads, plans = set(), set()
        for sentence in _sentences(to_gbnf(language, reach=True)):
            head, rest = sentence.split("\n", 1)
            rooms = read_reach(sentence)
            assert head == format_reach(rooms)
            heads.add(rooms)
            plans.add(parse_plan(rest))
        orders = {p for k in range(1, len(scene.rooms) + 1) for p in itertools.permutations(scene.rooms, k)}
        assert heads == orders
        assert plans == set(language.plans())
