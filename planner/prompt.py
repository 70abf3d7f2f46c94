"""The planner prompt: the rules of the paper's system prompt (Table A4) in our own words.

The model sees the scene exactly as the original's live loop sent it (lower-cased),
after a system prompt and a few worked examples given as earlier chat turns. The
examples are built from `Scene`s and solved by the symbolic planner, so they are
always in the real text format and always correct; none of them is a paper test scene.
Bump `PROMPT_VERSION` whenever the text changes: it is part of the plan-cache key.
"""

from __future__ import annotations

from jaxgrid.scene import HEADERS, Door, Scene, room_lines, scene_text

from planner.base import format_plan
from planner.scene_io import canonical_text, parse_scene
from planner.symbolic import shortest_plan
from planner.verify import VerifyResult

PROMPT_VERSION = "p1"

SYSTEM_PROMPT = """You plan for a robot in a grid world of one to four rooms.
Answer with a numbered list, one instruction per line, and nothing else.
Instructions: "go to <colour> <object>", "pick up <colour> <object>", "toggle <colour> <object>", "go to goal".
Objects: key, ball, box, door. Colours: red, green, blue, purple, yellow, grey.

Rules:
- Use as few steps as possible. Do not look for other routes.
- The last step is the mission.
- The robot reaches everything in its own room and in rooms joined to it by unlocked doors.
- A locked door opens when the robot toggles it while holding the key of the same colour. Pick up the key first. The key is used up.
- The robot holds one object at a time.
- Boxes open without a key. A box may hide a key of its own colour: if a needed key is not listed but a box of its colour is, toggle the box, then pick up the key.
- Name only objects in the scene. Never tell the robot to enter a room or to open an unlocked door."""

_TWO = ("left", "right")
_THREE = ("upper left", "lower left", "right")
_FOUR = ("upper left", "lower left", "upper right", "lower right")

EXAMPLE_SCENES = (
    Scene(("only",), (), {"only": ("red ball", "purple box", "green key", "blue door")}, "only", "pick up purple box"),
    Scene(_TWO, (Door(_TWO, "yellow", False),), {"left": ("red key", "goal"), "right": ("blue ball",)}, "right", "go to goal"),
    Scene(
        _TWO,
        (Door(_TWO, "blue", True),),
        {"left": ("blue key", "green ball"), "right": ("goal", "red box")},
        "left",
        "go to goal",
    ),
    Scene(
        _THREE,
        (
            Door(("upper left", "lower left"), "red", True),
            Door(("upper left", "right"), "grey", False),
            Door(("lower left", "right"), "purple", True),
        ),
        {"upper left": ("yellow ball",), "lower left": ("goal",), "right": ("purple box", "green key")},
        "right",
        "go to goal",
    ),
    Scene(
        _FOUR,
        (
            Door(("upper left", "lower left"), "green", True),
            Door(("upper right", "lower right"), "red", False),
            Door(("upper left", "upper right"), "yellow", True),
            Door(("lower left", "lower right"), "blue", True),
        ),
        {"upper left": ("grey ball",), "lower left": ("green box",), "upper right": ("goal",), "lower right": ("purple key",)},
        "lower right",
        "go to goal",
    ),
    Scene(
        _FOUR,
        (
            Door(("upper left", "lower left"), "purple", True),
            Door(("upper right", "lower right"), "grey", True),
            Door(("upper left", "upper right"), "red", True),
            Door(("lower left", "lower right"), "green", False),
        ),
        {"upper left": ("red key", "grey box"), "lower left": ("blue ball",), "upper right": (), "lower right": ("goal",)},
        "upper left",
        "go to goal",
    ),
)


def model_scene(text: str) -> str:
    """The scene as the model sees it: canonical, then lower-cased like the original's live loop."""
    return canonical_text(text).lower()


def examples() -> tuple[tuple[str, str], ...]:
    """(user scene, assistant plan) pairs of the few-shot turns."""
    pairs = []
    for scene in EXAMPLE_SCENES:
        plan = shortest_plan(scene)
        assert plan is not None, scene  # the examples are hand-written: fail loudly at import if one is wrong
        pairs.append((scene_text(scene).lower(), format_plan(plan)))
    return tuple(pairs)


EXAMPLES = examples()


def prefix_messages(system: str = SYSTEM_PROMPT, shots=EXAMPLES) -> list[dict]:
    """System prompt and worked examples: the part shared by every plan (kept warm in the KV cache)."""
    messages = [{"role": "system", "content": system}]
    for user, assistant in shots:
        messages += [{"role": "user", "content": user}, {"role": "assistant", "content": assistant}]
    return messages


def plan_messages(scene_text_: str, system: str = SYSTEM_PROMPT, shots=EXAMPLES) -> list[dict]:
    """The chat that asks for one plan."""
    return prefix_messages(system, shots) + [{"role": "user", "content": model_scene(scene_text_)}]


# The compact prompt: the plan instruction and the scene, nothing else. The LoRA adapter
# (train/finetune_planner.py) is trained on exactly these messages, so it is the prompt the
# backend sends whenever an adapter is loaded; no examples are needed, and a plan's prompt is
# about 60-170 tokens instead of ~1,500.
COMPACT_PROMPT_VERSION = "c1"
COMPACT_SYSTEM = "Write the shortest plan for the robot as numbered steps."


# How the compact prompt writes the scene (an adapter's `SCENE_FORMAT_KEY`): "text" is the scene text itself;
# "doors_by_room" lists each door among the items of both rooms it joins, with its lock state and the room on
# its other side, so that what the robot's room leads to is written next to the room (a reformatting of the
# same facts; nothing is inferred).
SCENE_FORMATS = ("text", "doors_by_room")


def doors_by_room(text: str) -> str:
    """The scene of `text` with its door lines moved into the rooms: each room's items, then one line per door of
    the room ("- locked grey door to the lower left room"), in description order. One room: the text unchanged."""
    scene = parse_scene(text)
    if scene.n_rooms == 1:
        return scene_text(scene)
    lines = ["The scene contains:", HEADERS[scene.n_rooms]]
    for room in scene.rooms:
        lines += room_lines(scene, room)
        for door in scene.doors:
            if room in door.rooms:
                other = door.rooms[1] if door.rooms[0] == room else door.rooms[0]
                lines.append(f"- {'locked' if door.locked else 'unlocked'} {door.colour} door to the {other} room")
    lines.append(f"Mission: {scene.mission}")
    return "\n".join(lines)


def compact_messages(scene_text_: str, scene_format: str = "text") -> list[dict]:
    """The chat of the compact prompt (system instruction + scene in `scene_format`), for a fine-tuned model."""
    if scene_format not in SCENE_FORMATS:
        raise ValueError(f"scene_format must be one of {SCENE_FORMATS}, got {scene_format!r}")
    scene = model_scene(scene_text_) if scene_format == "text" else doors_by_room(scene_text_).lower()
    return [{"role": "system", "content": COMPACT_SYSTEM}, {"role": "user", "content": scene}]


def repair_message(result: VerifyResult) -> dict:
    """The back-prompt after an invalid plan: the verifier's first failure, in words."""
    return {"role": "user", "content": f"That plan is wrong: {result.message()}. Write the whole corrected plan."}


def shorter_message(length: int, shortest: int) -> dict:
    """The back-prompt after a valid plan that is longer than it needs to be."""
    return {
        "role": "user",
        "content": f"That plan works but has {length} steps; a plan with {shortest} steps exists. Write the shorter plan.",
    }
