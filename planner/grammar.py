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

import dataclasses
import re
from dataclasses import dataclass

from jaxgrid.constants import ROOM_NAMES
from jaxgrid.missions import MISSION_TO_ID
from jaxgrid.scene import Scene

from planner.abstract import Reason, apply, initial_state, world_of
from planner.symbolic import candidate_steps

STEP_SETS = ("present", "useful", "valid")
_LITERAL = re.compile(r'"(?:[a-z ]+|\\n|\d+\. |reach: |, )"')
_ROOMS = frozenset(name for names in ROOM_NAMES.values() for name in names)
_RULE = re.compile(r"^([a-z][a-z0-9-]*) ::= (.+)$")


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


@dataclass(frozen=True)
class Node:
    """One line of a plan being written: its number, whether the mission may go here, and the steps that may.

    steps: (step, index of the node for the next line); indices always grow, so the
    language is a DAG and every plan in it is finite.
    """

    number: int
    ends: bool
    steps: tuple[tuple[str, int], ...]


@dataclass(frozen=True)
class PlanLanguage:
    """The set of plans a constrained decoder may write; `nodes[0]` is the first line. `rooms`: the scene's
    rooms, which a reach line (planner/reach.py) may list before the plan."""

    mission: str
    nodes: tuple[Node, ...]
    rooms: tuple[str, ...] = ()

    def plans(self, limit: int = 100_000):
        """Every plan of the language (for tests and small languages), depth first."""
        out = []

        def walk(index, prefix):
            if len(out) >= limit:
                return
            node = self.nodes[index]
            if node.ends:
                out.append(prefix + (self.mission,))
            for step, nxt in node.steps:
                walk(nxt, prefix + (step,))

        walk(0, ())
        return out


def plan_language(scene: Scene, max_steps: int = 10, steps: str = "useful") -> PlanLanguage:
    """Plans of at most `max_steps` lines ending with the scene's mission.

    steps "present" / "useful": any line but the last holds one of `allowed_steps`.
    steps "valid": the language follows the abstract world itself (see `_world_language`).
    """
    if not 1 <= max_steps <= 20:
        raise ValueError(f"max_steps must be in 1..20, got {max_steps}")
    if scene.mission not in MISSION_TO_ID:
        raise ValueError(f"unknown mission {scene.mission!r}")
    if steps == "valid":
        return dataclasses.replace(_world_language(scene, max_steps), rooms=scene.rooms)
    options = allowed_steps(scene, steps)
    nodes = tuple(
        Node(n, True, tuple((step, n) for step in options) if n < max_steps else ()) for n in range(1, max_steps + 1)
    )
    return PlanLanguage(scene.mission, _trim(nodes), scene.rooms)


def _trim(nodes: tuple[Node, ...]) -> tuple[Node, ...]:
    """Only the nodes reachable from the first (node indices are renumbered in order)."""
    keep, frontier = {0}, [0]
    while frontier:
        for _, nxt in nodes[frontier.pop()].steps:
            if nxt not in keep:
                keep.add(nxt)
                frontier.append(nxt)
    order = sorted(keep)
    index = {old: new for new, old in enumerate(order)}
    return tuple(Node(nodes[i].number, nodes[i].ends, tuple((s, index[n]) for s, n in nodes[i].steps)) for i in order)


def _world_language(scene: Scene, max_steps: int) -> PlanLanguage:
    """A language whose every plan is valid: one node per abstract world state.

    Each line may hold only a step whose preconditions hold after the lines before it,
    and only if the mission stays achievable afterwards; once the mission is
    achievable it is the only choice (anything else would lengthen the plan). So the
    model still chooses the route (which key, which box, which door), but cannot write
    an invalid plan. If the mission is unreachable the language is the mission alone.
    """
    world = world_of(scene)
    steps = candidate_steps(world)
    start = initial_state(world)
    order, depth, edges, finishing = [start], {start: 0}, {}, set()
    for state in order:  # breadth first; `order` grows while we walk it
        edges[state] = []
        if not isinstance(apply(world, state, scene.mission), Reason):
            finishing.add(state)
            continue
        if depth[state] + 2 > max_steps:
            continue
        for step in steps:
            nxt = apply(world, state, step)
            if isinstance(nxt, Reason) or nxt == state:  # a door toggled again changes nothing: no loops
                continue
            if nxt not in depth:  # each step adds one object or door to the changed set: depth is exact
                depth[nxt] = depth[state] + 1
                order.append(nxt)
            edges[state].append((step, nxt))
    live = set(finishing)
    for state in reversed(order):
        if any(nxt in live for _, nxt in edges[state]):
            live.add(state)
    if start not in live:
        return PlanLanguage(scene.mission, (Node(1, True, ()),))
    kept = [state for state in order if state in live]
    index = {state: i for i, state in enumerate(kept)}
    nodes = tuple(
        Node(depth[state] + 1, state in finishing, tuple((step, index[nxt]) for step, nxt in edges[state] if nxt in live))
        for state in kept
    )
    return PlanLanguage(scene.mission, nodes)


def _alternatives(strings) -> str:
    return " | ".join(f'"{s}"' for s in strings)


def _reach_rules(rooms: tuple[str, ...], then: str) -> list[str]:
    """GBNF rules of a reach line: "reach: " and then distinct rooms joined by ", ", ended by a newline and
    the rule `then`. One rule per set of rooms listed so far, defined before any larger set's, so no rule refers back."""
    sets = sorted(range(1, 1 << len(rooms)), key=lambda mask: (bin(mask).count("1"), mask))
    name = {mask: f"r{mask}" for mask in sets}
    lines = ["root ::= \"reach: \" (" + " | ".join(f'"{room}" {name[1 << i]}' for i, room in enumerate(rooms)) + ")"]
    for mask in sets:
        more = [f'"{room}" {name[mask | 1 << i]}' for i, room in enumerate(rooms) if not mask & 1 << i]
        body = f'"\\n" {then}' + (f' | ", " ({" | ".join(more)})' if more else "")
        lines.append(f"{name[mask]} ::= {body}")
    return lines


def to_gbnf(language: PlanLanguage, reach: bool = False) -> str:
    """The language as GBNF text, checked against the template (raises GrammarError otherwise); with `reach`,
    a reach line over `language.rooms` comes first."""
    if reach and not language.rooms:
        raise GrammarError("a reach line needs the language's rooms")
    first = "n0" if reach else "root"
    names = [first] + [f"n{i}" for i in range(1, len(language.nodes))]
    lines = _reach_rules(language.rooms, first) if reach else []
    for i, node in enumerate(language.nodes):
        groups: dict[int, list[str]] = {}
        for step, nxt in node.steps:
            groups.setdefault(nxt, []).append(step)
        choices = ["mission"] if node.ends else []
        for nxt, group in groups.items():
            steps = f'"{group[0]}"' if len(group) == 1 else f"({_alternatives(group)})"
            choices.append(f'{steps} "\\n" {names[nxt]}')
        body = choices[0] if len(choices) == 1 else f"({' | '.join(choices)})"
        lines.append(f'{names[i]} ::= "{node.number}. " {body}')
    lines.append(f"mission ::= {_alternatives([language.mission])}")
    text = "\n".join(lines) + "\n"
    check_grammar(text)
    return text


def plan_grammar(scene: Scene, max_steps: int = 10, steps: str = "useful") -> str:
    """GBNF text of `plan_language(scene, max_steps, steps)`."""
    return to_gbnf(plan_language(scene, max_steps, steps))


def _tokens(name: str, body: str) -> list[str]:
    tokens, pos = [], 0
    while pos < len(body):
        if body[pos] == " ":
            pos += 1
            continue
        match = re.compile(r'"[^"]*"|[a-z][a-z0-9-]*|[()|]').match(body, pos)
        if not match:
            raise GrammarError(f"rule {name!r}: characters outside the template at {body[pos:pos + 12]!r}")
        tokens.append(match.group())
        pos = match.end()
    return tokens


def _check_sequence(name: str, tokens: list[str], pos: int, rules: dict[str, str], later: set[str]) -> int:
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
            pos = _check_sequence(name, tokens, pos + 1, rules, later)
            if pos >= len(tokens) or tokens[pos] != ")":
                raise GrammarError(f"rule {name!r}: unbalanced '('")
        elif token.startswith('"'):
            if not _LITERAL.fullmatch(token):
                raise GrammarError(f"rule {name!r}: literal {token} outside the template")
            inner = token[1:-1]
            if re.fullmatch(r"[a-z ]+", inner) and inner not in MISSION_TO_ID and inner not in _ROOMS:
                raise GrammarError(f"rule {name!r}: {inner!r} is not a vocabulary subtask or a room name")
        else:
            if token not in rules:
                raise GrammarError(f"rule {name!r} refers to undefined rule {token!r}")
            if token not in later:
                raise GrammarError(f"rule {name!r} refers back to {token!r}: a possible recursion")
        items += 1
        pos += 1
    if not items:
        raise GrammarError(f"rule {name!r}: empty alternative")
    return pos


def check_grammar(text: str) -> None:
    """Raise GrammarError unless `text` is a grammar of `plan_grammar`'s template.

    Checks: one rule per line; rule names defined once and every referenced name
    defined; "root" present; literals only vocabulary subtasks, room names, numbers "N. ", "\\n", or a reach
    line's "reach: " and ", ";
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
        tokens = _tokens(name, body)
        pos = _check_sequence(name, tokens, 0, rules, set(names[index + 1 :]))
        if pos != len(tokens):
            raise GrammarError(f"rule {name!r}: unbalanced ')'")
