"""The start-state file: fixed first states of training episodes, saved as one `.npz`.

A file holds `format` (FORMAT), a JSON `summary` of how it was made, one array per
`jaxgrid.EnvState` field (`state.<field>`, leading axis = start states) and optionally the frames
seen before each start (`history.image`, `history.direction`: `load_history`). `train/plan_states.py`
makes such files from complex-mission subtask hand-overs; `train/ppo.py --start-states` loads
one (`load`) without importing the planner or the hierarchical loop.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

import jaxgrid

FORMAT = "jaxgrid-start-states/1"


class StartStatesError(ValueError):
    """A start-state file that is missing, unreadable or not of this format."""


def save(path: str | Path, starts: jaxgrid.EnvState, summary: dict, history=None) -> Path:
    """Write `starts` (an EnvState with a leading axis of start states), `summary` and, if given, `history` (the
    frames seen before each start: image (N, H, 7, 7, 3) and direction one-hot (N, H, 4) uint8, oldest first) to
    `path`; returns it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"state.{name}": np.asarray(value) for name, value in vars(starts).items()}
    if history is not None:
        arrays.update({"history.image": np.asarray(history[0], np.uint8), "history.direction": np.asarray(history[1], np.uint8)})
    with open(path, "wb") as f:  # an explicit file handle keeps numpy from appending ".npz"
        np.savez_compressed(f, format=np.asarray(FORMAT), summary=np.asarray(json.dumps(summary)), **arrays)
    return path


def load(path: str | Path, see_through_walls: bool = True) -> tuple[jaxgrid.EnvState, jaxgrid.Observation, dict]:
    """(start states, their first observations, summary), as numpy-backed pytrees; a clear
    StartStatesError for a missing, corrupt or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise StartStatesError(f"start-state file {path} does not exist (make one with train/plan_states.py)")
    try:
        with np.load(path, allow_pickle=False) as data:
            files = {name: data[name] for name in data.files}
    except Exception as err:  # zip, pickle or value errors: all mean "not a readable start-state file"
        raise StartStatesError(f"cannot read start-state file {path}: {type(err).__name__}: {err}") from None
    if files.get("format") is None or str(files["format"]) != FORMAT:
        raise StartStatesError(f"{path} is not a start-state file ({FORMAT}); make one with train/plan_states.py")
    like = jax.eval_shape(lambda k: jaxgrid.reset(k)[0], jax.random.key(0))
    fields = {}
    for name, spec in vars(like).items():
        value = files.get(f"state.{name}")
        if value is None or value.shape[1:] != spec.shape or value.dtype != spec.dtype:
            got = "missing" if value is None else f"{value.dtype}{list(value.shape)}"
            raise StartStatesError(f"{path}: field {name!r} is {got}, expected {spec.dtype}[N, {', '.join(map(str, spec.shape))}]")
        fields[name] = value
    counts = {v.shape[0] for v in fields.values()}
    if len(counts) != 1 or 0 in counts:
        raise StartStatesError(f"{path}: the fields disagree on the number of start states or hold none ({sorted(counts)})")
    states = jaxgrid.EnvState(**fields)
    if not np.all((states.mission_id >= 0) & (states.mission_id < jaxgrid.NUM_MISSIONS)):
        raise StartStatesError(f"{path}: mission ids outside 0..{jaxgrid.NUM_MISSIONS - 1}")
    obs = jax.device_get(jax.jit(jax.vmap(jaxgrid.observe, in_axes=(0, None)), static_argnums=1)(states, see_through_walls))
    return states, obs, json.loads(str(files["summary"]))


def load_history(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(image (N, H, 7, 7, 3), direction (N, H, 4)) uint8: the frames before each start of the file at `path`
    (`load` checks the rest); a StartStatesError if it has none (files made before train/plan_states.py kept them)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if "history.image" not in data.files or "history.direction" not in data.files:
                raise StartStatesError(f"{path} holds no frame history (remake it with train/plan_states.py)")
            image, direction = data["history.image"], data["history.direction"]
            count = data["state.step_count"].shape[0]
    except StartStatesError:
        raise
    except Exception as err:
        raise StartStatesError(f"cannot read start-state file {path}: {type(err).__name__}: {err}") from None
    if image.dtype != np.uint8 or direction.dtype != np.uint8 or image.shape[0] != count or image.shape[2:] != (7, 7, 3) \
            or direction.shape != (count, image.shape[1], 4):
        raise StartStatesError(f"{path}: history of shapes {image.shape} and {direction.shape} does not fit {count} starts")
    return image, direction
