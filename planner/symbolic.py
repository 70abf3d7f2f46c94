"""Exact shortest plans by breadth-first search over the abstract world.

The reference for the planner benchmark, the fallback of the verified LLM mode, and
the solvability check of generated scenes. Only steps that change the abstract state
are searched (toggle a box, pick up a key, toggle a locked door); the mission is the
last step. Candidate steps are tried in description order, so among equally short
plans the one naming earlier-listed objects wins, deterministically.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

from jaxgrid.scene import Scene

from planner.abstract import Reason, State, World, apply, initial_state, world_of
from planner.base import PlanResult, format_plan
from planner.scene_io import parse_scene


def candidate_steps(world: World) -> tuple[str, ...]:
    """Every state-changing subtask the scene allows, in tie-break order."""
    steps = []
    for item in world.order:
        colour_kind = item.rsplit(" ", 1)
        if len(colour_kind) != 2:
            continue
        kind = colour_kind[1]
        if kind == "box":
            steps.append(f"toggle {item}")
        elif kind == "key":
            steps.append(f"pick up {item}")
        elif kind == "door" and item not in world.item_room:
            d = world.door_colours.index(colour_kind[0])
            if world.door_locked[d]:
                steps.append(f"toggle {item}")
    return tuple(steps)


def shortest_plan(scene: Scene, max_steps: int = 16) -> tuple[str, ...] | None:
    """A shortest plan ending with the mission, or None if the mission is unreachable."""
    world = world_of(scene)
    steps = candidate_steps(world)
    start = initial_state(world)
    parents: dict[State, tuple[State, str] | None] = {start: None}
    queue = deque([(start, 0)])
    while queue:
        state, depth = queue.popleft()
        if not isinstance(apply(world, state, world.mission), Reason):
            plan = [world.mission]
            while parents[state] is not None:
                state, step = parents[state]
                plan.append(step)
            return tuple(reversed(plan))
        if depth + 1 >= max_steps:
            continue
        for step in steps:
            nxt = apply(world, state, step)
            if isinstance(nxt, Reason) or nxt in parents:
                continue
            parents[nxt] = (state, step)
            queue.append((nxt, depth + 1))
    return None


@dataclass(frozen=True)
class SymbolicPlanner:
    """`Planner` backend that returns the exact shortest plan of the parsed scene text."""

    name: str = "symbolic"

    def plan(self, scene_text: str) -> PlanResult:
        start = time.perf_counter()
        steps = shortest_plan(parse_scene(scene_text))
        latency = time.perf_counter() - start
        if steps is None:
            return PlanResult(steps=None, raw_text="", path="symbolic", latency_s=latency, error="no plan reaches the mission")
        return PlanResult(steps=steps, raw_text=format_plan(steps), path="symbolic", latency_s=latency)
