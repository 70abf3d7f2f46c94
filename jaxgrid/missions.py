"""The fixed table of every subtask string the world can produce, and the tokenizer.

A mission is identified by an integer id into `MISSIONS`; the observation carries both
the id and the 32 character tokens, so a network can embed each distinct mission once
per batch (see `MISSION_TOKENS`).
"""

from __future__ import annotations

import numpy as np

from jaxgrid.constants import BALL, BOX, COLOURS, DOOR, GOAL, KEY, OBJECT_NAMES

# --- Tokenizer (SPEC Part B 1.4) -----------------------------------------------------
VOCAB = (" ", "\n", "-", ":", ",", ".") + tuple("abcdefghijklmnopqrstuvwxyz")
VOCAB_SIZE = len(VOCAB)  # 32
MISSION_LENGTH = 32
_CHAR_TO_TOKEN = {c: i for i, c in enumerate(VOCAB)}


def tokenize(text: str, length: int = MISSION_LENGTH) -> np.ndarray:
    """Lower-case `text` and map each character to its vocabulary index, zero-padded."""
    text = text.lower()
    bad = sorted({c for c in text if c not in _CHAR_TO_TOKEN})
    if bad:
        raise ValueError(f"characters {bad!r} are not in the 32-symbol mission vocabulary")
    if len(text) > length:
        raise ValueError(f"mission {text!r} has {len(text)} characters, more than {length}")
    tokens = np.zeros(length, dtype=np.int32)
    tokens[: len(text)] = [_CHAR_TO_TOKEN[c] for c in text]
    return tokens


def detokenize(tokens) -> str:
    """Inverse of `tokenize` (trailing padding spaces are stripped)."""
    return "".join(VOCAB[int(t)] for t in np.asarray(tokens)).rstrip(" ")


# --- Subtask kinds -------------------------------------------------------------------
GOTO_OBJECT, TOGGLE, PICKUP, GOTO_GOAL = range(4)
KIND_NAMES = ("goto_object", "toggle", "pickup", "goto_goal")
KIND_VERBS = ("go to", "toggle", "pick up", "go to")
# Which object types each kind can target (SPEC Part B 1.6).
KIND_TARGET_TYPES = {
    GOTO_OBJECT: (KEY, BALL, BOX, DOOR),
    TOGGLE: (BOX, DOOR),
    PICKUP: (KEY, BALL, BOX),
}


def _build_table():
    strings, kinds, types, colours = [], [], [], []
    for kind in (GOTO_OBJECT, TOGGLE, PICKUP):
        for obj_type in KIND_TARGET_TYPES[kind]:
            for colour, colour_name in enumerate(COLOURS):
                strings.append(f"{KIND_VERBS[kind]} {colour_name} {OBJECT_NAMES[obj_type]}")
                kinds.append(kind)
                types.append(obj_type)
                colours.append(colour)
    strings.append("go to goal")
    kinds.append(GOTO_GOAL)
    types.append(GOAL)
    colours.append(0)
    return (
        tuple(strings),
        np.array(kinds, np.int32),
        np.array(types, np.int32),
        np.array(colours, np.int32),
    )


MISSIONS, MISSION_KIND, MISSION_TARGET_TYPE, MISSION_TARGET_COLOUR = _build_table()
NUM_MISSIONS = len(MISSIONS)  # 55
MISSION_TO_ID = {m: i for i, m in enumerate(MISSIONS)}
GOTO_GOAL_ID = MISSION_TO_ID["go to goal"]
MISSION_TOKENS = np.stack([tokenize(m) for m in MISSIONS])  # (55, 32) int32


def mission_id(text: str) -> int:
    """Id of a subtask string; raises a ValueError naming the string if unknown."""
    key = " ".join(text.lower().split())
    if key not in MISSION_TO_ID:
        raise ValueError(f"unknown subtask {text!r}; expected one of the {NUM_MISSIONS} strings in jaxgrid.MISSIONS")
    return MISSION_TO_ID[key]


def mission_for(kind: int, obj_type: int, colour: int) -> int:
    """Id of the mission of `kind` targeting (obj_type, colour), as a NumPy lookup."""
    if kind == GOTO_GOAL:
        return GOTO_GOAL_ID
    return mission_id(f"{KIND_VERBS[kind]} {COLOURS[colour]} {OBJECT_NAMES[obj_type]}")


# (kind, type, colour) -> id, as a dense table for jitted lookups; -1 where invalid.
MISSION_LOOKUP = np.full((4, len(OBJECT_NAMES), len(COLOURS)), -1, np.int32)
for _i in range(NUM_MISSIONS):
    MISSION_LOOKUP[MISSION_KIND[_i], MISSION_TARGET_TYPE[_i], MISSION_TARGET_COLOUR[_i]] = _i
MISSION_LOOKUP[GOTO_GOAL, GOAL, :] = GOTO_GOAL_ID
