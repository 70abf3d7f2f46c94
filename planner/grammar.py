"""A GBNF grammar per scene, so that every constrained answer parses and names only scene objects.

The grammar is "1. <step>\\n2. <step>\\n...N. <mission>": numbered lines, each a subtask
of the executor's vocabulary whose object is present in the scene or possibly hidden in
a present box, and the last line forced to be the mission (after it the grammar is
complete, so the model must stop: tiny models never stop on their own).

An invalid grammar crashes llama.cpp (a segfault, not an exception), so grammars are
only ever built from one fixed template whose literals come from `jaxgrid.MISSIONS`,
and `check_grammar` re-parses every generated text against that template before it is
handed to llama.cpp.
"""

from __future__ import annotations

import re

from jaxgrid.missions import MISSION_TO_ID
from jaxgrid.scene import Scene

from planner.abstract import world_of
from planner.symbolic import candidate_steps

GRAMMAR_VERSION = "g1"
STEP_SETS = ("useful", "present")
_LITERAL = re.compile(r'"(?:[a-z ]+|\\n|\d+\. )"')
_RULE = re.compile(r"^([a-z][a-z-]*) ::= (.+)$")


class GrammarError(ValueError):
    """A grammar text that does not follow the template (never given to llama.cpp)."""


def allowed_steps(scene: Scene, steps: str = "useful") -> tuple[str, ...]:
    """Subtasks a non-final line may hold, in description order, never the mission itself.

    "useful": only the steps that change the abstract world (toggle a box, pick up a
    key, toggle a locked door) - a plan never needs any other step before its mission.
    "present": every vocabulary subtask whose object is present or possibly hidden.
    """
    world = world_of(scene)
    if steps == "useful":
        chosen = candidate_steps(world)
    elif steps == "present":
        chosen = []
        for item in world.order:
            kind = item.rsplit(" ", 1)[-1]
            for verb, kinds in (("go to", "key ball box door"), ("pick up", "key ball box"), ("toggle", "box door")):
                if kind in kinds.split():
                    chosen.append(f"{verb} {item}")
    else:
        raise ValueError(f"steps must be one of {STEP_SETS}, got {steps!r}")
    return tuple(step for step in dict.fromkeys(chosen) if step in MISSION_TO_ID and step != scene.mission)


def _alternatives(strings) -> str:
    return " | ".join(f'"{s}"' for s in strings)


def plan_grammar(scene: Scene, max_steps: int = 10, steps: str = "useful") -> str:
    """GBNF text for plans of at most `max_steps` lines ending with the scene's mission."""
    if not 1 <= max_steps <= 20:
        raise ValueError(f"max_steps must be in 1..20, got {max_steps}")
    if scene.mission not in MISSION_TO_ID:
        raise ValueError(f"unknown mission {scene.mission!r}")
    options = allowed_steps(scene, steps)
    lines = []
    if options:
        body = "mission"
        for n in range(max_steps, 1, -1):  # innermost first: line n must be the mission
            body = f'"{n}. " ({body})' if n == max_steps else f'"{n}. " (mission | step "\\n" {body})'
        lines.append(f'root ::= "1. " (mission | step "\\n" {body})' if max_steps > 1 else 'root ::= "1. " mission')
        lines.append(f"step ::= {_alternatives(options)}")
    else:
        lines.append('root ::= "1. " mission')
    lines.append(f"mission ::= {_alternatives([scene.mission])}")
    text = "\n".join(lines) + "\n"
    check_grammar(text)
    return text


def _tokens(name: str, body: str) -> list[str]:
    tokens, pos = [], 0
    while pos < len(body):
        if body[pos] == " ":
            pos += 1
            continue
        match = re.compile(r'"[^"]*"|[a-z][a-z-]*|[()|]').match(body, pos)
        if not match:
            raise GrammarError(f"rule {name!r}: characters outside the template at {body[pos:pos + 12]!r}")
        tokens.append(match.group())
        pos = match.end()
    return tokens


def _check_sequence(name: str, tokens: list[str], pos: int, rules: dict[str, str]) -> int:
    """Check alternatives of non-empty sequences until a ')' or the end; return the position after."""
    items = 0
    while pos < len(tokens):
        token = tokens[pos]
        if token == ")":
            break
        if token == "|":
            if not items:
                raise GrammarError(f"rule {name!r}: empty alternative")
            items = 0
            pos += 1
            continue
        if token == "(":
            pos = _check_sequence(name, tokens, pos + 1, rules)
            if pos >= len(tokens) or tokens[pos] != ")":
                raise GrammarError(f"rule {name!r}: unbalanced '('")
        elif token.startswith('"'):
            if not _LITERAL.fullmatch(token):
                raise GrammarError(f"rule {name!r}: literal {token} outside the template")
            inner = token[1:-1]
            if re.fullmatch(r"[a-z ]+", inner) and inner not in MISSION_TO_ID:
                raise GrammarError(f"rule {name!r}: {inner!r} is not a vocabulary subtask")
        else:
            if token not in rules:
                raise GrammarError(f"rule {name!r} refers to undefined rule {token!r}")
            if token in (name, "root"):
                raise GrammarError(f"rule {name!r}: recursion through {token!r}")
        items += 1
        pos += 1
    if not items:
        raise GrammarError(f"rule {name!r}: empty alternative")
    return pos


def check_grammar(text: str) -> None:
    """Raise GrammarError unless `text` is a grammar of `plan_grammar`'s template.

    Checks: one rule per line; rule names defined once and every referenced name
    defined; "root" present; literals only vocabulary subtasks, numbers "N. " or "\\n";
    parentheses balanced; no empty alternative or rule; no quantifiers; no recursion
    (rules may refer only to rules defined after them, so none can reach itself).
    """
    rules: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        match = _RULE.match(line)
        if not match:
            raise GrammarError(f"grammar line {number} is not 'name ::= body': {line!r}")
        name, body = match.groups()
        if name in rules:
            raise GrammarError(f"rule {name!r} defined twice")
        rules[name] = body
    if next(iter(rules), None) != "root":
        raise GrammarError("the first rule must be root")
    names = list(rules)
    for index, (name, body) in enumerate(rules.items()):
        later = {n: rules[n] for n in names[index + 1 :]}
        tokens = _tokens(name, body)
        pos = _check_sequence(name, tokens, 0, later | {name: body})
        if pos != len(tokens):
            raise GrammarError(f"rule {name!r}: unbalanced ')'")
