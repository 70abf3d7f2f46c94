"""Write a jaxgrid state into the real `minigrid` package, for parity tests.

Only world dynamics are compared: the mirror is a plain `MiniGridEnv` whose grid,
agent, carried object, box contents, step count and max_steps are copied from one
(unbatched) jaxgrid state. SPEC A1's used-up key is mirrored by `step_mirrored`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Box, Door, Key, WorldObj
from minigrid.minigrid_env import MiniGridEnv

from jaxgrid.constants import BOX, EMPTY, GRID_SIZE, TOGGLE


def _obj(obj_type: int, colour: int, state: int, contents: int = 0):
    obj = WorldObj.decode(int(obj_type), int(colour), int(state))
    if obj_type == BOX and contents > EMPTY:
        obj.contains = WorldObj.decode(int(contents), int(colour), 0)
    return obj


class MirrorEnv(MiniGridEnv):
    def __init__(self, state, max_steps: int, see_through_walls: bool):
        self._src = {f.name: np.asarray(getattr(state, f.name)) for f in dataclasses.fields(state)}
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: "parity"),
            grid_size=GRID_SIZE,
            max_steps=max_steps,
            see_through_walls=see_through_walls,
            agent_view_size=7,
        )

    def _gen_grid(self, width, height):
        src = self._src
        self.grid = Grid(width, height)
        for x in range(width):
            for y in range(height):
                t, c, s = src["grid"][x, y]
                if t > EMPTY:
                    self.grid.set(x, y, _obj(t, c, s, src["box_contents"][x, y]))
        self.agent_pos = (int(src["agent_pos"][0]), int(src["agent_pos"][1]))
        self.agent_dir = int(src["agent_dir"])
        self.mission = "parity"

    def load(self):
        """reset() and then the fields reset() clears."""
        self.reset(seed=0)
        src = self._src
        t, c, contents = src["carrying"]
        self.carrying = _obj(t, c, 0, contents) if t > EMPTY else None
        self.step_count = int(src["step_count"])
        return self.gen_obs()


def step_mirrored(env: MirrorEnv, action: int, key_used_up: bool):
    """env.step, then SPEC A1's rule: a key that unlocks its door leaves the hands."""
    front = env.grid.get(*env.front_pos)
    was_locked = isinstance(front, Door) and front.is_locked
    obs, reward, terminated, truncated, _ = env.step(action)
    if key_used_up and action == TOGGLE and was_locked and not front.is_locked:
        assert isinstance(env.carrying, Key) and env.carrying.color == front.color
        env.carrying = None
        obs = env.gen_obs()
    return obs, reward, terminated, truncated


def carried_code(env: MiniGridEnv) -> tuple[int, int]:
    if env.carrying is None:
        return (0, 0)
    return (OBJECT_TO_IDX[env.carrying.type], COLOR_TO_IDX[env.carrying.color])


def grid_codes(env: MiniGridEnv) -> tuple[np.ndarray, np.ndarray]:
    """The whole grid as `Grid.encode()` gives it (each cell's own `encode()`, empty cells (1, 0, 0)) and what
    each box holds as object codes, both (width, height)-indexed; one pass over the row-major cell list."""
    codes = np.zeros((env.height * env.width, 3), np.uint8)
    codes[:, 0] = OBJECT_TO_IDX["empty"]
    boxes = np.zeros(env.height * env.width, np.uint8)
    for k, cell in enumerate(env.grid.grid):
        if cell is not None:
            codes[k] = cell.encode()
            if isinstance(cell, Box) and cell.contains is not None:
                boxes[k] = OBJECT_TO_IDX[cell.contains.type]
    return codes.reshape(env.height, env.width, 3).transpose(1, 0, 2), boxes.reshape(env.height, env.width).T
