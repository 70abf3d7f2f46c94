"""Environment ids, one per training task and room count: `make(env_id) -> (env, params)`.

    JaxGrid-<Task>-v0      the task's world as the paper trains it (`params_for_task`: 2-4 rooms)
    JaxGrid-<Task>-R<n>-v0 the same with exactly n rooms (1 = the whole 9x9 interior)

with <Task> one of GoToGoal, GoToObject, Pickup, Toggle (one subtask kind each), All (the four kinds
mixed) and Complex (go to the goal behind locked doors). The Gymnasium adapter registers the same ids.
"""

from __future__ import annotations

import difflib

from jaxgrid.functional_env import JaxGridEnv
from jaxgrid.params import TASKS, EnvParams, params_for_task

TASK_NAMES = {
    "goto_goal": "GoToGoal",
    "goto_object": "GoToObject",
    "pickup": "Pickup",
    "toggle": "Toggle",
    "all": "All",
    "complex": "Complex",
}
assert tuple(TASK_NAMES) == TASKS
ROOM_COUNTS = (1, 2, 3, 4)
VERSION = 0


def id_for(task: str, rooms: int | None = None) -> str:
    """The id of `task` (a name in `jaxgrid.TASKS`) with `rooms` rooms, or its default room counts."""
    suffix = "" if rooms is None else f"-R{rooms}"
    return f"JaxGrid-{TASK_NAMES[task]}{suffix}-v{VERSION}"


_SPECS: dict[str, tuple[str, int | None]] = {
    id_for(task, rooms): (task, rooms) for task in TASKS for rooms in (None, *ROOM_COUNTS)
}


def registered_environments() -> tuple[str, ...]:
    """Every id `make` accepts, task by task (the default room counts first, then R1..R4)."""
    return tuple(_SPECS)


def spec(env_id: str) -> tuple[str, int | None]:
    """(task, room count or None for the task's default) of an id; a ValueError names close ids."""
    if env_id in _SPECS:
        return _SPECS[env_id]
    close = difflib.get_close_matches(str(env_id), _SPECS, n=3, cutoff=0.6)
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    raise ValueError(
        f"unknown jaxgrid env id {env_id!r}; {hint}valid ids are JaxGrid-<Task>[-R<rooms>]-v{VERSION} with Task in "
        f"{', '.join(TASK_NAMES.values())} and rooms in {ROOM_COUNTS} (jaxgrid.registered_environments() lists all "
        f"{len(_SPECS)})"
    )


def params_for_id(env_id: str, **overrides) -> EnvParams:
    """The `EnvParams` of an id; keyword overrides replace fields (e.g. `see_through_walls=False`).
    An id with a room count fixes `room_counts`: overriding it is an error."""
    task, rooms = spec(env_id)
    if rooms is not None:
        if "room_counts" in overrides and tuple(overrides["room_counts"]) != (rooms,):
            raise ValueError(
                f"{env_id} has {rooms} room(s); use {id_for(task)} to choose room_counts yourself"
            )
        overrides = dict(overrides, room_counts=(rooms,))
    return params_for_task(task, **overrides)


def make(env_id: str, **overrides) -> tuple[JaxGridEnv, EnvParams]:
    """(env, params) for an id, as `gymnax.make` returns them; `overrides` as in `params_for_id`."""
    params = params_for_id(env_id, **overrides)
    return JaxGridEnv(default_params=params, name=env_id), params
