"""Static environment parameters, validated at construction.

`EnvParams` is a frozen, hashable dataclass registered as a pytree with no leaves, so
jitted functions specialise on it (structural choices like the room counts or the view
mode change the program) and invalid settings fail here, in Python, with a clear
message instead of deep inside XLA.
"""

from __future__ import annotations

import dataclasses

import jax

from jaxgrid.constants import MAX_STEPS
from jaxgrid.missions import KIND_NAMES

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
        if not self.room_counts or any(n not in (1, 2, 3, 4) for n in self.room_counts):
            raise ValueError(f"room_counts must be a non-empty subset of (1, 2, 3, 4), got {self.room_counts!r}")
        if len(set(self.room_counts)) != len(self.room_counts):
            raise ValueError(f"room_counts has duplicates: {self.room_counts!r}")
        unknown = [s for s in self.subtasks if s not in KIND_NAMES]
        if not self.subtasks or unknown:
            raise ValueError(f"unknown subtask kinds {unknown!r}; expected a non-empty subset of {KIND_NAMES}")
        for name in ("p_locked", "p_open", "p_key_in_box"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if not isinstance(self.max_steps, int) or self.max_steps <= 0:
            raise ValueError(f"max_steps must be a positive integer, got {self.max_steps!r}")

    def replace(self, **changes) -> EnvParams:
        return dataclasses.replace(self, **changes)


jax.tree_util.register_static(EnvParams)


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
