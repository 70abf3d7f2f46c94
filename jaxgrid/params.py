"""Static environment parameters, validated at construction.

`EnvParams` is a frozen, hashable dataclass registered as a pytree with no leaves, so
jitted functions specialise on it (structural choices like the room counts or the view
mode change the program) and invalid settings fail here, in Python, with a clear
message instead of deep inside XLA.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from jaxgrid.constants import MAX_STEPS
from jaxgrid.missions import KIND_NAMES

# R(n) for every step count is one float32 constant of the jitted step: 400 kB at this bound
MAX_STEPS_LIMIT = 100_000

TASKS = ("goto_goal", "goto_object", "pickup", "toggle", "all", "complex")


@dataclasses.dataclass(frozen=True)
class EnvParams:
    """What kind of world `reset` generates and how `step` scores it.

    room_counts: room counts to draw from uniformly (1 = the whole 9x9 interior).
    subtasks: subtask kinds drawn uniformly per episode (names from `KIND_NAMES`).
    all_doors_open: subtask training setting (doors unlocked, 50% open); otherwise each
        between-room door is locked with probability `p_locked` (complex missions).
    p_key_in_box: probability that a door's key is hidden in a box of its colour.
    decoy_doors: one locked door standing inside each room (as many as colours allow).
    key_used_up: SPEC A1's deviation: a key that unlocks its door leaves the hands.
    hierarchical: `done` never ends the episode (it hands control back to the caller)
        and stepping onto the goal pays the reward whatever the subtask.
    see_through_walls: the original's view; False gives MiniGrid's exact occlusion.
    max_steps: the episode budget, 1 to `MAX_STEPS_LIMIT`.

    Every field is type-checked (a bool field takes only True or False, `max_steps` only an
    integer): a TypeError or ValueError names the field.
    """

    room_counts: tuple[int, ...] = (2, 3, 4)
    subtasks: tuple[str, ...] = KIND_NAMES
    all_doors_open: bool = True
    p_locked: float = 0.5
    p_open: float = 0.5
    p_key_in_box: float = 0.5
    decoy_doors: bool = True
    key_used_up: bool = True
    hierarchical: bool = False
    see_through_walls: bool = True
    max_steps: int = MAX_STEPS

    def __post_init__(self):
        for name in ("room_counts", "subtasks"):
            if not isinstance(getattr(self, name), tuple):
                raise TypeError(f"{name} must be a tuple, got {type(getattr(self, name)).__name__} {getattr(self, name)!r}")
        if not self.room_counts or any(not _is_int(n) or n not in (1, 2, 3, 4) for n in self.room_counts):
            raise ValueError(f"room_counts must be a non-empty subset of (1, 2, 3, 4), got {self.room_counts!r}")
        if len(set(self.room_counts)) != len(self.room_counts):
            raise ValueError(f"room_counts has duplicates: {self.room_counts!r}")
        unknown = [s for s in self.subtasks if not isinstance(s, str) or s not in KIND_NAMES]
        if not self.subtasks or unknown:
            raise ValueError(f"unknown subtask kinds {unknown!r}; expected a non-empty subset of {KIND_NAMES}")
        for name in ("all_doors_open", "decoy_doors", "key_used_up", "hierarchical", "see_through_walls"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"{name} must be a bool (True or False), got {getattr(self, name)!r}")
        for name in ("p_locked", "p_open", "p_key_in_box"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise TypeError(f"{name} must be a number, got {value!r}")
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if not _is_int(self.max_steps):
            raise TypeError(f"max_steps must be an integer, got {self.max_steps!r}")
        if not 0 < self.max_steps <= MAX_STEPS_LIMIT:
            raise ValueError(f"max_steps must be in [1, {MAX_STEPS_LIMIT:,}] (the reward table is baked into "
                             f"the program), got {self.max_steps!r}")  # fmt: skip

    def replace(self, **changes) -> EnvParams:
        return dataclasses.replace(self, **changes)


jax.tree_util.register_static(EnvParams)


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def params_for_task(task: str, **overrides) -> EnvParams:
    """The world each training task of the paper uses (SPEC Part B 4, last paragraph)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    if task == "complex":
        base = EnvParams(subtasks=("goto_goal",), all_doors_open=False, decoy_doors=False)
    elif task == "all":
        base = EnvParams()
    else:
        base = EnvParams(subtasks=(task,))
    return base.replace(**overrides)
