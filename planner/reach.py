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
    while True:
        joined = [room for room in scene.rooms if room not in rooms and any(
            not door.locked and room in door.rooms and (set(door.rooms) - {room}) <= set(rooms) for door in scene.doors)]
        if not joined:
            return tuple(rooms)
        rooms.append(joined[0])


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
            if not line.startswith(REACH_PREFIX.strip()):
                return None
            rest = line[len(REACH_PREFIX.strip()) :].strip()
            return tuple(room.strip() for room in rest.split(",") if room.strip())
    return None
