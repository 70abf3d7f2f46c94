"""The abstract world a plan acts on: rooms, doors, keys and boxes, without positions.

One model of the rules serves both the symbolic planner (search over `apply`) and the
verifier (fold `apply` over a plan), so the two can never disagree. The rules are the
ones that matter for plans (SPEC A1): one object carried at a time; a locked door opens
when toggled while holding the key of its colour and the key is used up; unlocked doors
are opened by the executor itself; toggling a box replaces it by its content (a key of
its colour, or nothing); between-room doors are the only way between rooms; stepping
onto the goal ends the episode.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from jaxgrid.missions import MISSION_TO_ID
from jaxgrid.scene import Scene

from planner.scene_io import parse_item


class Reason(str, enum.Enum):
    """Why a step (or a plan) fails; stable strings so benchmarks can count them."""

    EMPTY_PLAN = "empty_plan"
    UNKNOWN_SUBTASK = "unknown_subtask"  # not one of the 55 strings of jaxgrid.MISSIONS
    NO_SUCH_OBJECT = "no_such_object"  # neither listed nor possibly hidden in a listed box
    NOT_REVEALED = "not_revealed"  # a key still inside its unopened box
    OBJECT_GONE = "object_gone"  # used up, opened, or picked up (and no longer there)
    OBJECT_CARRIED = "object_carried"  # the target is in the robot's hands
    UNREACHABLE = "unreachable"  # in a room behind a locked door
    HANDS_FULL = "hands_full"  # pick up while already carrying something
    LOCKED_WITHOUT_KEY = "locked_without_key"  # toggle a locked door without holding its key
    STEP_AFTER_GOAL = "step_after_goal"  # the episode ended on the goal
    MISSION_NOT_ACHIEVED = "mission_not_achieved"  # the last step is not the mission


@dataclass(frozen=True)
class World:
    """The static facts of a scene that plans are checked against.

    item_room: room of every listed item except between-room doors ("goal" included).
    hidden: box item -> the item it holds ("red box" -> "red key"), truth or assumption.
    order: every item a plan may name, in description order (doors first, a hidden key
        right after its box); the symbolic planner's deterministic tie-break.
    """

    rooms: tuple[str, ...]
    door_colours: tuple[str, ...]
    door_rooms: tuple[tuple[str, str], ...]
    door_locked: tuple[bool, ...]
    item_room: dict[str, str]
    hidden: dict[str, str]
    order: tuple[str, ...]
    agent_room: str
    mission: str
    carrying: str | None


@dataclass(frozen=True)
class State:
    """What a plan can change: unlocked doors, the held object, objects gone or revealed."""

    unlocked: frozenset[int]
    carrying: str | None
    gone: frozenset[str]
    revealed: frozenset[str]
    at_goal: bool = False


def possible_contents(scene: Scene) -> dict[str, str]:
    """Box item -> hidden item. Unknown contents (a parsed text) follow the generator's rule.

    The generator hides a key only for a locked between-room door, in the box of the
    door's colour. So with no `box_contents`, "c box" is taken to hold "c key" when a
    locked door of colour c exists and that key is neither listed nor carried (each
    (type, colour) exists at most once). On generated scenes this matches the truth in
    98-100% of scenes and never misses a real hidden key (measured on 3000 layouts);
    "any box may hold its key" matched in only 37-53%.
    """
    listed = {item for items in scene.objects.values() for item in items}
    if scene.box_contents:
        return {
            f"{colour} box": f"{colour} {content}"
            for colour, content in scene.box_contents.items()
            if f"{colour} box" in listed
        }
    locked = {door.colour for door in scene.doors if door.locked}
    hidden = {}
    for box in sorted(item for item in listed if item.endswith(" box")):
        colour = box.split(" ")[0]
        key = f"{colour} key"
        if colour in locked and key not in listed and key != scene.carrying:
            hidden[box] = key
    return hidden


def world_of(scene: Scene) -> World:
    """Static facts of a structured scene."""
    hidden = possible_contents(scene)
    item_room, order = {}, [f"{door.colour} door" for door in scene.doors]
    for room in scene.rooms:
        for item in scene.objects.get(room, ()):
            item_room[item] = room
            order.append(item)
            if item in hidden:
                order.append(hidden[item])
    for box, content in hidden.items():
        item_room[content] = item_room[box]
    return World(
        rooms=tuple(scene.rooms),
        door_colours=tuple(door.colour for door in scene.doors),
        door_rooms=tuple(tuple(door.rooms) for door in scene.doors),
        door_locked=tuple(door.locked for door in scene.doors),
        item_room=item_room,
        hidden=hidden,
        order=tuple(order),
        agent_room=scene.agent_room,
        mission=scene.mission,
        carrying=scene.carrying,
    )


def initial_state(world: World) -> State:
    gone = frozenset({world.carrying}) if world.carrying else frozenset()
    return State(unlocked=frozenset(), carrying=world.carrying, gone=gone, revealed=frozenset())


def reachable_rooms(world: World, state: State) -> frozenset[str]:
    """Rooms connected to the robot's through doors that are (or were made) unlocked."""
    rooms, frontier = {world.agent_room}, [world.agent_room]
    while frontier:
        room = frontier.pop()
        for d, (a, b) in enumerate(world.door_rooms):
            if world.door_locked[d] and d not in state.unlocked:
                continue
            for here, there in ((a, b), (b, a)):
                if here == room and there not in rooms:
                    rooms.add(there)
                    frontier.append(there)
    return frozenset(rooms)


def split_subtask(subtask: str) -> tuple[str, str] | None:
    """(verb, target) of a vocabulary subtask: ("pick up", "red key"), ("go to", "goal"); None if unknown."""
    if subtask not in MISSION_TO_ID:
        return None
    for verb in ("go to", "pick up", "toggle"):
        if subtask.startswith(verb + " "):
            return verb, subtask[len(verb) + 1 :]
    return None


def _door_index(world: World, target: str) -> int | None:
    colour, kind = parse_item(target) or ("", "")
    if kind == "door" and target not in world.item_room and colour in world.door_colours:
        return world.door_colours.index(colour)
    return None


def _locate(world: World, state: State, target: str) -> tuple[frozenset[str], Reason | None]:
    """Rooms from which `target` can be reached (one, or a door's two), or why it cannot be targeted."""
    door = _door_index(world, target)
    if door is not None:
        return frozenset(world.door_rooms[door]), None
    if target not in world.item_room:
        return frozenset(), Reason.NO_SUCH_OBJECT
    if target == state.carrying:
        return frozenset(), Reason.OBJECT_CARRIED
    if target in state.gone:
        return frozenset(), Reason.OBJECT_GONE
    is_hidden = target in world.hidden.values()
    if is_hidden and target not in state.revealed:
        box = next(box for box, content in world.hidden.items() if content == target)
        return frozenset(), Reason.OBJECT_GONE if box in state.gone else Reason.NOT_REVEALED
    return frozenset({world.item_room[target]}), None


def apply(world: World, state: State, subtask: str) -> State | Reason:
    """The state after one subtask, or the reason its preconditions fail."""
    if state.at_goal:
        return Reason.STEP_AFTER_GOAL
    parsed = split_subtask(subtask)
    if parsed is None:
        return Reason.UNKNOWN_SUBTASK
    verb, target = parsed
    rooms, why = _locate(world, state, target)
    if why is not None:
        return why
    if not rooms & reachable_rooms(world, state):
        return Reason.UNREACHABLE
    if verb == "go to":
        return State(state.unlocked, state.carrying, state.gone, state.revealed, at_goal=target == "goal")
    if verb == "pick up":
        if state.carrying is not None:
            return Reason.HANDS_FULL
        return State(state.unlocked, target, state.gone | {target}, state.revealed)
    door = _door_index(world, target)
    if door is not None:
        if not world.door_locked[door] or door in state.unlocked:
            return state  # the executor opens and closes unlocked doors itself: no abstract change
        if state.carrying != f"{world.door_colours[door]} key":
            return Reason.LOCKED_WITHOUT_KEY
        return State(state.unlocked | {door}, None, state.gone, state.revealed)  # the key is used up
    if target.endswith(" box"):
        content = world.hidden.get(target)
        revealed = state.revealed | {content} if content else state.revealed
        return State(state.unlocked, state.carrying, state.gone | {target}, revealed)
    return state  # a door standing inside a room: toggling it changes nothing a plan needs
