"""Scene text -> structured `Scene`: the inverse of `jaxgrid.scene.scene_text`.

The planner's input is text (as in the paper), but the symbolic planner, the verifier
and the grammar need the structure. The original LLM loop sends the text lower-cased
and stripped, so parsing ignores case and surrounding whitespace and always returns the
canonical form (room names and items lower-case, rooms and doors in description order).
A parsed scene knows nothing of box contents: `box_contents` is left empty.
"""

from __future__ import annotations

import re

from jaxgrid.constants import COLOURS, DOOR_ROOMS, ROOM_NAMES
from jaxgrid.missions import MISSION_TO_ID
from jaxgrid.scene import HEADERS, Door, Scene, scene_text

ITEM_TYPES = ("key", "ball", "box", "door")
_HEADER_ROOMS = {text.lower(): n for n, text in HEADERS.items()}
_DOOR_RE = re.compile(
    r"there is (?P<lock>a locked|an unlocked) (?P<colour>\w+) door between the (?:(?P<a>.+?) and (?P<b>.+?) )?rooms?\.?$"
)
_SECTION_RE = re.compile(r"(?P<room>.+?) room contains:$")


class SceneParseError(ValueError):
    """A scene text that does not follow SPEC Part B 2; the message names the line."""


ECHO_CHARS = 80  # how much of a bad line or mission an error message quotes


def clip(text: str, limit: int = ECHO_CHARS) -> str:
    """`text`, or its first `limit` characters and how long it was: error messages stay one short line."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} chars)"


def _fail(number: int, line: str, why: str):
    raise SceneParseError(f"scene line {number}: {clip(line)!r}: {why}")


def parse_item(item: str) -> tuple[str, str] | None:
    """("<colour>", "<type>") of an item string, ("", "goal") for the goal, None if malformed."""
    if item == "goal":
        return "", "goal"
    parts = item.split(" ")
    if len(parts) == 2 and parts[0] in COLOURS and parts[1] in ITEM_TYPES:
        return parts[0], parts[1]
    return None


def _clean_mission(raw: str) -> str:
    # The paper's own few-shot examples end the mission with a stray apostrophe.
    return " ".join(raw.strip().strip("'\".").split())


def parse_scene(text: str) -> Scene:
    """Structured scene of a description; raises `SceneParseError` (a ValueError) naming the bad line."""
    if not isinstance(text, str):
        raise SceneParseError(f"scene text must be a string, got {type(text).__name__}")
    lines = [(i + 1, " ".join(raw.strip().lower().split())) for i, raw in enumerate(text.strip().splitlines())]
    lines = [(i, line) for i, line in lines if line]
    if not lines:
        raise SceneParseError("scene text is empty")
    number, line = lines[0]
    if line != "the scene contains:":
        _fail(number, line, "expected 'The scene contains:' as the first line")
    rest = lines[1:]
    if not rest:
        raise SceneParseError("scene text ends after 'The scene contains:'")

    number, line = rest[0]
    if line in _HEADER_ROOMS:
        n_rooms = _HEADER_ROOMS[line]
        rest = rest[1:]
    elif line.startswith("- "):
        n_rooms = 1  # the paper's single-room examples omit "Only one room."
    else:
        _fail(number, line, f"expected a room header, one of {sorted(HEADERS.values())}")
    names = ROOM_NAMES[n_rooms]

    doors: dict[tuple[int, int], Door] = {}
    objects: dict[str, list[str]] = {room: [] for room in names}
    seen_sections: set[str] = set()
    seen_items: dict[str, int] = {}
    agent_room = names[0] if n_rooms == 1 else None
    room = names[0] if n_rooms == 1 else None
    mission = None

    def add_item(number: int, line: str, item: str):
        if item in seen_items:
            _fail(number, line, f"{item!r} is listed twice (first on line {seen_items[item]}); each object is unique")
        seen_items[item] = number

    for number, line in rest:
        if mission is not None:
            _fail(number, line, "text after the 'Mission:' line")
        if line.startswith("mission:"):
            mission = _clean_mission(line[len("mission:") :])
            if mission not in MISSION_TO_ID:
                _fail(number, line, f"unknown mission {clip(mission)!r}; expected a subtask of jaxgrid.MISSIONS")
            continue
        door = _DOOR_RE.match(line)
        if door:
            if n_rooms == 1:
                _fail(number, line, "a single-room scene has no between-room doors")
            if room is not None and n_rooms > 1:
                _fail(number, line, "door lines must come before the room sections")
            colour = door["colour"]
            if colour not in COLOURS:
                _fail(number, line, f"unknown colour {colour!r}; expected one of {COLOURS}")
            if n_rooms == 2:
                pair = (0, 1)
            else:
                if door["a"] not in names or door["b"] not in names:
                    _fail(number, line, f"unknown rooms; this scene's rooms are {names}")
                a, b = names.index(door["a"]), names.index(door["b"])
                pair = (min(a, b), max(a, b))
                if pair not in DOOR_ROOMS[n_rooms]:
                    _fail(number, line, f"the {door['a']} and {door['b']} rooms share no wall with a door")
            if pair in doors:
                _fail(number, line, "a second door between the same rooms")
            add_item(number, line, f"{colour} door")
            doors[pair] = Door(rooms=(names[pair[0]], names[pair[1]]), colour=colour, locked=door["lock"] == "a locked")
            continue
        section = _SECTION_RE.match(line)
        if section:
            if n_rooms == 1:
                _fail(number, line, "a single-room scene has no room sections")
            if section["room"] not in names:
                _fail(number, line, f"unknown room {section['room']!r}; this scene's rooms are {names}")
            if section["room"] in seen_sections:
                _fail(number, line, "this room is described twice")
            room = section["room"]
            seen_sections.add(room)
            continue
        if line.startswith("- "):
            item = line[2:].strip()
            if room is None:
                _fail(number, line, "an object line before any room section")
            if item == "robot":
                if n_rooms > 1:
                    if agent_room is not None:
                        _fail(number, line, "a second robot")
                    agent_room = room
                continue
            if parse_item(item) is None:
                _fail(number, line, f"unknown object; expected 'goal' or '<colour> <type>' with types {ITEM_TYPES}")
            add_item(number, line, item)
            objects[room].append(item)
            continue
        _fail(number, line, "not a header, door line, room section, '- object' line or 'Mission:' line")

    if mission is None:
        raise SceneParseError("scene text has no 'Mission:' line")
    if n_rooms > 1:
        missing = [name for name in names if name not in seen_sections]
        if missing:
            raise SceneParseError(f"scene text describes no {' / '.join(missing)} room")
        missing_doors = [pair for pair in DOOR_ROOMS[n_rooms] if pair not in doors]
        if missing_doors:
            raise SceneParseError(
                "scene text has no door between the "
                + "; ".join(f"{names[a]} and {names[b]} rooms" for a, b in missing_doors)
            )
        if agent_room is None:
            raise SceneParseError("scene text has no '- robot' line")
    return Scene(
        rooms=names,
        doors=tuple(doors[pair] for pair in DOOR_ROOMS[n_rooms]),
        objects={name: tuple(objects[name]) for name in names},
        agent_room=agent_room,
        mission=mission,
    )


def canonical_text(text: str) -> str:
    """The description rendered back in the original's exact (capitalised) format."""
    return scene_text(parse_scene(text))
