"""render draws MiniGrid-style frames of a state; `python -m jaxgrid` writes them as PNG and GIF.

Most tests draw hand-built states (no layout generation, so they are fast and exact); the
CLI tests run the real command in a subprocess.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from jaxgrid.__main__ import _build_parser, _params, load_policy, main, PolicyError
from jaxgrid.constants import (
    BALL,
    BOX,
    DOOR,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    EMPTY,
    GOAL,
    GREEN,
    GREY,
    GRID_SIZE,
    KEY,
    WALL,
)
from jaxgrid.params import EnvParams, params_for_task
from jaxgrid.render import PALETTE, episode_caption, render, visible_cells
from jaxgrid.state import EnvState

REPO = Path(__file__).resolve().parents[1]
RED, WALL_GREY = (255, 0, 0), (100, 100, 100)
OCCLUDED = EnvParams(see_through_walls=False)


def hand_state(pos=(3, 3), direction=0, carrying=(0, 0, 0)) -> EnvState:
    """Two rooms split by a wall at x = 5 holding one door of each state; a key, ball, box, goal."""
    grid = np.zeros((GRID_SIZE, GRID_SIZE, 3), np.uint8)
    grid[..., 0] = EMPTY
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = (WALL, GREY, 0)
    grid[5, 1:10] = (WALL, GREY, 0)
    grid[5, 2] = (DOOR, 0, DOOR_OPEN)
    grid[5, 4] = (DOOR, 1, DOOR_CLOSED)
    grid[5, 6] = (DOOR, 2, DOOR_LOCKED)
    grid[7, 2], grid[7, 4], grid[7, 6] = (KEY, 3, 0), (BALL, 4, 0), (BOX, 2, 0)
    grid[8, 8] = (GOAL, GREEN, 0)
    return EnvState(
        grid=grid,
        box_contents=np.zeros((GRID_SIZE, GRID_SIZE), np.uint8),
        agent_pos=np.array(pos, np.int32),
        agent_dir=np.int32(direction),
        carrying=np.array(carrying, np.uint8),
        step_count=np.int32(7),
        mission_id=np.int32(0),
        toggled_target=np.bool_(False),
        n_rooms=np.int32(2),
        door_pos=np.zeros((4, 2), np.int32),
        listed=np.zeros((13, 2), np.int32),
    )


def tile_at(img, x, y, tile=32):
    return img[y * tile : (y + 1) * tile, x * tile : (x + 1) * tile]


def pixel(img, x, y, fx, fy, tile=32):
    """The pixel at fraction (fx, fy) of cell (x, y)'s tile (y grows downwards)."""
    return tuple(int(v) for v in tile_at(img, x, y, tile)[int(fy * tile), int(fx * tile)])


# --- the picture ------------------------------------------------------------------------------


def test_shape_and_dtype():
    state = hand_state()
    img = render(state)
    assert img.shape == (GRID_SIZE * 32, GRID_SIZE * 32, 3) and img.dtype == np.uint8
    assert render(state, tile=16).shape == (GRID_SIZE * 16, GRID_SIZE * 16, 3)
    captioned = render(state, caption=episode_caption(state, action=2, reward=0.5))
    assert captioned.shape[1] == img.shape[1] and captioned.shape[0] > img.shape[0]
    np.testing.assert_array_equal(captioned[: img.shape[0]], img)  # the caption only adds a strip below


def test_agent_is_a_red_triangle_that_points_where_it_faces():
    red = []
    for direction in range(4):
        img = render(hand_state((3, 3), direction), highlight=False)
        red.append(np.all(tile_at(img, 3, 3) == RED, axis=-1))
        assert not np.any(np.all(tile_at(img, 2, 3) == RED, axis=-1))  # only the agent's tile
    # facing +x: the tip is on the right, the tile's top and bottom middle are floor
    img = render(hand_state((3, 3), 0), highlight=False)
    assert pixel(img, 3, 3, 0.7, 0.5) == RED and pixel(img, 3, 3, 0.2, 0.5) == RED
    assert pixel(img, 3, 3, 0.5, 0.2) != RED and pixel(img, 3, 3, 0.5, 0.8) != RED
    assert pixel(img, 3, 3, 0.93, 0.5) != RED
    cols = np.nonzero(red[0].any(axis=0))[0]
    assert red[0][:, cols[0]].sum() > 3 * red[0][:, cols[-1]].sum()  # wide base on the left, narrow tip right
    # each direction is the same triangle turned clockwise (y grows downwards) by a quarter turn per step
    for direction in range(1, 4):
        mismatched = int((red[direction] != np.rot90(red[0], -direction)).sum())
        assert mismatched <= 2, (direction, mismatched)


def test_tiles_use_minigrid_colours():
    img = render(hand_state((3, 3), 0), highlight=False)
    assert pixel(img, 0, 0, 0.5, 0.5) == WALL_GREY
    assert pixel(img, 5, 8, 0.5, 0.5) == WALL_GREY
    assert pixel(img, 8, 8, 0.5, 0.5) == (0, 255, 0)  # goal
    assert pixel(img, 2, 2, 0.5, 0.5) == (0, 0, 0)  # floor
    assert pixel(img, 2, 2, 0.01, 0.5) == WALL_GREY  # grid line on the tile's left edge
    assert pixel(img, 7, 4, 0.5, 0.5) == (255, 255, 0)  # yellow ball
    assert pixel(img, 7, 6, 0.15, 0.5) == (0, 0, 255)  # blue box outline ...
    assert pixel(img, 7, 6, 0.5, 0.35) == (0, 0, 0)  # ... hollow
    assert pixel(img, 5, 2, 0.02, 0.5) == (255, 0, 0)  # open red door: frame only
    assert pixel(img, 5, 2, 0.5, 0.5) == (0, 0, 0)
    assert pixel(img, 5, 4, 0.5, 0.5) == (0, 255, 0)  # closed green door: filled
    assert pixel(img, 5, 4, 0.75, 0.5) == (0, 0, 0)  # with a handle
    assert pixel(img, 5, 6, 0.3, 0.5) == tuple(int(v) for v in np.round(0.45 * PALETTE[2]))  # locked: dark panel
    assert pixel(img, 5, 6, 0.70, 0.55) == (0, 0, 255)  # and a keyhole in the door's colour


def test_view_is_shaded_lighter():
    state = hand_state((3, 3), 0)
    plain, lit = render(state, highlight=False), render(state)
    mask = visible_cells(state)
    assert mask.sum() == 7 * 7 and mask[3:10, 0:7].all()  # facing +x from (3, 3): x in 3..9, y in 0..6
    for x in range(GRID_SIZE):
        for y in range(GRID_SIZE):
            brighter = tile_at(lit, x, y).astype(int).sum() > tile_at(plain, x, y).astype(int).sum()
            assert brighter == mask[x, y], (x, y)


def test_occlusion_shades_fewer_cells():
    # facing the dividing wall across the closed door at (5, 4): the other room is hidden
    state = hand_state((4, 4), 0)
    state = state.replace(grid=state.grid.copy())
    state.grid[5, 2] = (WALL, GREY, 0)  # no open door to look through
    open_view, occluded = visible_cells(state), visible_cells(state, OCCLUDED)
    assert occluded.sum() < open_view.sum()
    assert not occluded[6:].any() and occluded[5, 4] and occluded[4, 4]
    assert (occluded & ~open_view).sum() == 0
    lit_pixels = lambda img: int((img.astype(int).sum(-1) > 0).sum())  # noqa: E731
    assert lit_pixels(render(state, OCCLUDED)) < lit_pixels(render(state))


@pytest.mark.parametrize("see_through_walls", [True, False])
def test_shaded_cells_are_minigrids_highlight(see_through_walls):
    """The shaded area is the one MiniGrid's own renderer highlights, in both view modes."""
    from minigrid.core.grid import Grid
    from minigrid.core.mission import MissionSpace
    from minigrid.minigrid_env import MiniGridEnv

    class Mirror(MiniGridEnv):
        def __init__(self, state):
            self.state = state
            super().__init__(mission_space=MissionSpace(mission_func=lambda: "look"), grid_size=GRID_SIZE,
                             max_steps=121, see_through_walls=see_through_walls, agent_view_size=7)

        def _gen_grid(self, width, height):
            self.grid, _ = Grid.decode(np.asarray(self.state.grid))
            self.agent_pos = tuple(int(v) for v in self.state.agent_pos)
            self.agent_dir = int(self.state.agent_dir)

    params = EnvParams(see_through_walls=see_through_walls)
    for pos, direction in [((3, 3), 0), ((4, 4), 0), ((4, 2), 0), ((6, 5), 2), ((2, 8), 3), ((9, 1), 1), ((8, 7), 3)]:
        state = hand_state(pos, direction)
        env = Mirror(state)
        env.reset()
        captured = {}
        env.grid.render = lambda *args, highlight_mask=None, **kw: captured.setdefault("mask", highlight_mask)
        env.get_full_render(highlight=True, tile_size=8)
        np.testing.assert_array_equal(visible_cells(state, params), captured["mask"], err_msg=str((pos, direction)))


def test_carried_object_is_drawn_on_the_agent():
    empty = render(hand_state((3, 3), 1), highlight=False)
    carrying = render(hand_state((3, 3), 1, carrying=(KEY, 4, 0)), highlight=False)
    diff = np.any(empty != carrying, axis=-1)
    rows, cols = np.nonzero(diff)
    assert diff.any() and set(rows // 32) == {3} and set(cols // 32) == {3}  # only on the agent's tile
    assert np.all(tile_at(carrying, 3, 3) == (255, 255, 0), axis=-1).any()  # in the key's yellow
    assert pixel(carrying, 3, 3, 0.5, 0.7) == RED  # the triangle still points down


def test_batched_state_needs_an_index():
    states = [hand_state((3, 3), 0), hand_state((6, 5), 2)]
    batch = jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *states)
    with pytest.raises(ValueError, match="batched.*index="):
        render(batch)
    np.testing.assert_array_equal(render(batch, index=1), render(states[1]))
    with pytest.raises(ValueError, match="not batched"):
        render(states[0], index=0)


def test_bad_tile_size_is_rejected():
    with pytest.raises(ValueError, match="tile"):
        render(hand_state(), tile=4)


@pytest.mark.parametrize("direction", [7, -1])
def test_an_out_of_range_direction_is_a_clear_error(direction):
    with pytest.raises(ValueError, match=f"cannot draw agent_dir {direction}: a direction is 0-3"):
        render(hand_state(direction=direction))


def test_caption_names_mission_subtask_step_action_reward():
    state = hand_state()
    lines = episode_caption(state, EnvParams(), action=5, reward=0.25, mission="go to goal")
    text = "\n".join(lines)
    assert "mission: go to goal" in text and "subtask: go to red key" in text
    assert "step 7/121" in text and "action: toggle" in text and "reward: 0.25" in text


# --- the command line ---------------------------------------------------------------------------


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "jaxgrid", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"})


@pytest.mark.slow
def test_cli_demo_writes_a_png_and_a_gif(tmp_path):
    policy = tmp_path / "my_policy.py"
    policy.write_text("def forward(key, obs):\n    return 2\n")
    result = run_cli("demo", "--out-dir", str(tmp_path / "out"), "--seed", "3", "--steps", "3",
                     "--policy", f"{policy}:forward", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "The scene contains:" in result.stdout and "Mission: go to goal" in result.stdout
    with Image.open(tmp_path / "out" / "scene.png") as png:
        assert png.format == "PNG" and png.size[0] == GRID_SIZE * 32 and png.size[1] > GRID_SIZE * 32
    with Image.open(tmp_path / "out" / "episode.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == 4 and gif.size[0] == GRID_SIZE * 32


@pytest.mark.slow
def test_cli_bad_policy_is_a_clear_error(tmp_path):
    result = run_cli("episode", "--out", str(tmp_path / "e.gif"), "--policy", "no_such_pkg.policies:act", cwd=tmp_path)
    assert result.returncode == 2
    assert "cannot import 'no_such_pkg.policies'" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "e.gif").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["scene", "--task", "fly"], "invalid choice: 'fly'"),
        (["scene", "--seed", "-1"], "seed must be in"),
        (["scene", "--seed", "abc"], "seed must be an integer"),
        (["episode", "--steps", "0"], "positive integer"),
        (["scene", "--rooms", "5"], "invalid choice: 5"),
        (["scene", "--tile", "2"], "tile must be at least"),
        (["episode", "--policy", "jaxgrid.render:no_such_function"], "has no attribute 'no_such_function'"),
        (["episode", "--policy", "not-a-module-path"], "must be 'random' or 'module:function'"),
        (["demo", "--policy", "missing_file.py:act"], "no such file: missing_file.py"),
    ],
)
def test_cli_bad_arguments_exit_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_options_become_params():
    parser, commands = _build_parser()
    args = parser.parse_args(["episode", "--task", "pickup", "--rooms", "3", "1", "--occlusion"])
    params = _params(args, commands["episode"])
    assert params.subtasks == ("pickup",) and params.room_counts == (1, 3) and not params.see_through_walls
    args = parser.parse_args(["scene"])
    assert _params(args, commands["scene"]) == params_for_task("complex")  # the default task
    assert load_policy("random")(jax.random.key(0), None) in range(6)
    with pytest.raises(PolicyError, match="is a str, not a function"):
        load_policy("jaxgrid.render:__doc__")
