"""The reach line: the rooms the robot can walk to now, written by a fine-tuned model before its plan.

Whether the goal (or a key) is behind a locked door depends on a path of unlocked doors, often
through a third room; a 135M model asked for the plan's first step directly gets this wrong on
multi-room scenes (most of the stage-8 adapter's misses were `unreachable` steps). An adapter trained
with `answer_format` "reach" first writes

    reach: <the robot's room>, <a room joined to a listed one by an unlocked door>, ...

then the numbered plan. The rooms come in a fixed order a model can follow one door at a time: the
robot's room, then repeatedly the first room in the scene's order that an unlocked door joins to a
room already listed. The line is the model's own reasoning: grammars only spell it (any room of
the scene, each once), nothing checks it, and plans are parsed without it.
"""

from __future__ import annotations

from jaxgrid.scene import Scene

REACH_PREFIX = "reach: "
ANSWER_FORMATS = ("plan", "reach")  # what a fine-tuned adapter writes: the plan alone, or the reach line first


def reachable_rooms(scene: Scene) -> tuple[str, ...]:
    """The rooms the robot can walk to before any step, in the reach line's order."""
    rooms = [scene.agent_room]
    while (room := next((r for r in scene.rooms if r not in rooms and any(
            not d.locked and r in d.rooms and set(d.rooms) - {r} <= set(rooms) for d in scene.doors)), None)) is not None:
        rooms.append(room)
    return tuple(rooms)


def format_reach(rooms) -> str:
    return REACH_PREFIX + ", ".join(rooms)


def format_answer(scene: Scene, plan, answer_format: str) -> str:
    """What an adapter of `answer_format` is trained to write for `scene`: the plan, after the reach line if asked."""
    from planner.base import format_plan

    if answer_format not in ANSWER_FORMATS:
        raise ValueError(f"answer_format must be one of {ANSWER_FORMATS}, got {answer_format!r}")
    head = format_reach(reachable_rooms(scene)) + "\n" if answer_format == "reach" else ""
    return head + format_plan(plan)


def read_reach(text: str) -> tuple[str, ...] | None:
    """The rooms of the answer's reach line (its first non-empty line), or None when it has none."""
    for line in text.splitlines():
        line = line.strip().lower()
        if line:
            head = REACH_PREFIX.strip()
            if not line.startswith(head):
                return None
            rest = line[len(head) :].strip()
            return tuple(room.strip() for room in rest.split(",") if room.strip())
    return None
