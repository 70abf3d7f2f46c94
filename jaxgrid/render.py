"""Pictures of a world for people: MiniGrid-style top-down frames, on the host.

`render(state)` draws one env's full 11x11 grid: MiniGrid's tiles and colours, the
agent as a red triangle pointing where it faces, the cells it sees shaded lighter
(exactly the cells its observation shows, so MiniGrid occlusion shades fewer when
`params.see_through_walls` is False), the carried object drawn small on the agent and
an optional caption strip below. It is NumPy and PIL, never traced: call it outside
jitted code, on a state fetched from the device.

Tiles are drawn at 3x resolution from shape masks in tile coordinates (0..1, y down) and
averaged down, as MiniGrid does; each distinct tile is drawn once and cached.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import imageio.v3 as iio
import jax
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from jaxgrid.constants import (
    ACTION_NAMES,
    BALL,
    BOX,
    COLOURS,
    DOOR,
    DOOR_CLOSED,
    DOOR_LOCKED,
    DOOR_OPEN,
    EMPTY,
    GOAL,
    GRID_SIZE,
    KEY,
    UNSEEN,
    WALL,
)
from jaxgrid.missions import MISSIONS
from jaxgrid.observation import VIEW_OFFSETS, egocentric_image
from jaxgrid.params import EnvParams
from jaxgrid.state import EnvState

# MiniGrid's palette (minigrid.core.constants.COLORS), in colour-code order.
PALETTE = np.array(
    [(255, 0, 0), (0, 255, 0), (0, 0, 255), (112, 39, 195), (255, 255, 0), (100, 100, 100)], np.float64
)
assert len(PALETTE) == len(COLOURS)
AGENT_RGB = (255, 0, 0)
GRID_LINE_RGB = (100, 100, 100)
UNKNOWN_RGB = (255, 0, 255)  # a code the world should never hold: make it impossible to miss
CAPTION_BG, CAPTION_FG = (24, 24, 24), (235, 235, 235)
HIGHLIGHT_ALPHA = 0.3  # MiniGrid's highlight_img: blend 30% white
SUPERSAMPLE = 3
MIN_TILE = 8

# MiniGrid's agent triangle, pointing +x; rotated per direction below.
_TRIANGLE = ((0.12, 0.19), (0.87, 0.50), (0.12, 0.81))
# The carried object sits on the triangle's incircle (centre and radius of _TRIANGLE's).
_CARRY_CX, _CARRY_CY, _CARRY_R = 0.327, 0.5, 0.2


# --- shape masks over tile coordinates ---------------------------------------------------


def _rect(x, y, x0, x1, y0, y1):
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)


def _circle(x, y, cx, cy, r):
    return (x - cx) ** 2 + (y - cy) ** 2 <= r * r


def _triangle(x, y, a, b, c):
    def side(p, q):  # sign of the cross product (q - p) x (point - p)
        return (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0])

    s1, s2, s3 = side(a, b), side(b, c), side(c, a)
    return ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))


def _rotate(x, y, direction):
    """Coordinates seen from a frame turned by `direction` quarter turns clockwise (y down),
    so a shape drawn pointing +x in the turned frame points along `direction`."""
    return [(x, y), (y, 1 - x), (1 - x, 1 - y), (1 - y, x)][direction]


def _draw_object(img, x, y, obj_type: int, colour: int, state: int):
    """Paint one world object (MiniGrid's glyphs) into `img` at coordinates (x, y)."""
    c = PALETTE[colour % len(PALETTE)]
    if obj_type in (EMPTY, UNSEEN):
        return
    if obj_type == WALL:
        img[_rect(x, y, 0, 1, 0, 1)] = c
    elif obj_type == GOAL:
        img[_rect(x, y, 0, 1, 0, 1)] = c
    elif obj_type == BALL:
        img[_circle(x, y, 0.5, 0.5, 0.31)] = c
    elif obj_type == KEY:
        img[_rect(x, y, 0.50, 0.63, 0.31, 0.88)] = c  # shaft
        img[_rect(x, y, 0.38, 0.50, 0.59, 0.66)] = c  # teeth
        img[_rect(x, y, 0.38, 0.50, 0.81, 0.88)] = c
        img[_circle(x, y, 0.56, 0.28, 0.190)] = c  # ring
        img[_circle(x, y, 0.56, 0.28, 0.064)] = 0
    elif obj_type == BOX:
        img[_rect(x, y, 0.12, 0.88, 0.12, 0.88)] = c
        img[_rect(x, y, 0.18, 0.82, 0.18, 0.82)] = 0
        img[_rect(x, y, 0.16, 0.84, 0.47, 0.53)] = c  # the lid's line across
    elif obj_type == DOOR and state == DOOR_OPEN:
        img[_rect(x, y, 0, 1, 0, 1)] = c  # frame only: the doorway is passable
        img[_rect(x, y, 0.08, 0.92, 0.08, 0.92)] = 0
    elif obj_type == DOOR and state == DOOR_CLOSED:
        img[_rect(x, y, 0, 1, 0, 1)] = c  # a solid panel with a black inset line and handle
        img[_rect(x, y, 0.06, 0.94, 0.06, 0.94)] = 0
        img[_rect(x, y, 0.10, 0.90, 0.10, 0.90)] = c
        img[_circle(x, y, 0.75, 0.50, 0.08)] = 0
    elif obj_type == DOOR and state == DOOR_LOCKED:
        img[_rect(x, y, 0, 1, 0, 1)] = c  # a dark panel in a bright frame, with a keyhole
        img[_rect(x, y, 0.06, 0.94, 0.06, 0.94)] = 0.45 * c
        img[_circle(x, y, 0.70, 0.44, 0.07)] = c
        img[_rect(x, y, 0.67, 0.73, 0.44, 0.62)] = c
    else:
        img[_rect(x, y, 0.2, 0.8, 0.2, 0.8)] = UNKNOWN_RGB


@functools.lru_cache(maxsize=4096)
def _tile(cell: tuple[int, int, int], agent_dir: int | None, carrying: tuple[int, int], highlight: bool, tile: int):
    """One (tile, tile, 3) uint8 tile: floor and grid lines, object, agent, carried object, highlight."""
    n = tile * SUPERSAMPLE
    coords = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid(coords, coords, indexing="xy")  # x along columns, y along rows
    img = np.zeros((n, n, 3), np.float64)
    img[_rect(x, y, 0, 0.031, 0, 1) | _rect(x, y, 0, 1, 0, 0.031)] = GRID_LINE_RGB
    _draw_object(img, x, y, *cell)
    if agent_dir is not None:
        rx, ry = _rotate(x, y, agent_dir)
        img[_triangle(rx, ry, *_TRIANGLE)] = AGENT_RGB
        if carrying[0] > EMPTY:
            img[_circle(rx, ry, _CARRY_CX, _CARRY_CY, _CARRY_R)] = 0
            scale = 1.85 * _CARRY_R  # the glyph's drawing (box corners included) just inside the incircle
            cx = (rx - _CARRY_CX) / scale + 0.5  # upright in the world frame, whatever the direction
            cy = (ry - _CARRY_CY) / scale + 0.5
            gx, gy = _rotate(cx, cy, (4 - agent_dir) % 4)
            inside = _circle(rx, ry, _CARRY_CX, _CARRY_CY, _CARRY_R)
            glyph = np.zeros_like(img)
            _draw_object(glyph, gx, gy, carrying[0], carrying[1], 0)
            img[inside] = glyph[inside]
    if highlight:
        img += HIGHLIGHT_ALPHA * (255.0 - img)
    img = img.reshape(tile, SUPERSAMPLE, tile, SUPERSAMPLE, 3).mean(axis=(1, 3))
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    out.flags.writeable = False  # cached: shared by every frame that uses it
    return out


# --- the state ------------------------------------------------------------------------------


def _one_env(state: EnvState, index) -> EnvState:
    """The single env to draw, as NumPy arrays; a batched state needs `index`."""
    grid = np.asarray(state.grid)
    batch_shape = grid.shape[:-3]
    if grid.shape[-3:] != (GRID_SIZE, GRID_SIZE, 3):
        raise ValueError(f"expected a grid of shape (..., {GRID_SIZE}, {GRID_SIZE}, 3), got {grid.shape}")
    if batch_shape and index is None:
        raise ValueError(
            f"render draws one env, but this state is batched with batch shape {batch_shape}; "
            f"pass index= (e.g. index=0) to choose the env"
        )
    if not batch_shape and index is not None:
        raise ValueError(f"index={index!r} was given but the state is not batched (grid shape {grid.shape})")
    one = jax.tree_util.tree_map(lambda a: np.asarray(a)[index] if batch_shape else np.asarray(a), state)
    if np.asarray(one.grid).shape != (GRID_SIZE, GRID_SIZE, 3):
        raise ValueError(f"index={index!r} does not select a single env of batch shape {batch_shape}")
    if not 0 <= int(one.agent_dir) <= 3:
        raise ValueError(f"cannot draw agent_dir {int(one.agent_dir)}: a direction is 0-3 (right, down, left, up)")
    if not all(0 <= int(v) < GRID_SIZE for v in one.agent_pos):
        raise ValueError(f"cannot draw agent_pos {tuple(int(v) for v in one.agent_pos)}: outside the {GRID_SIZE}x{GRID_SIZE} grid")
    return one


@functools.partial(jax.jit, static_argnums=1)
def _view_image(state: EnvState, see_through_walls: bool):
    return egocentric_image(state, see_through_walls)


def visible_cells(state: EnvState, params: EnvParams | None = None, index=None) -> np.ndarray:
    """(11, 11) bool [x, y]: the world cells the agent's observation shows right now.

    Read from the observation itself (an occluded view cell is encoded as type 0), so the
    shading is exactly what the agent sees. A batched state needs `index`, as in `render`.
    """
    state = _one_env(state, index)
    params = EnvParams() if params is None else params
    seen = np.asarray(_view_image(state, params.see_through_walls))[..., 0] != UNSEEN  # (7, 7) [view x, view y]
    offsets = VIEW_OFFSETS[int(state.agent_dir)]
    xs = int(state.agent_pos[0]) + offsets[..., 0]
    ys = int(state.agent_pos[1]) + offsets[..., 1]
    inside = (xs >= 0) & (xs < GRID_SIZE) & (ys >= 0) & (ys < GRID_SIZE)
    mask = np.zeros((GRID_SIZE, GRID_SIZE), bool)
    mask[xs[seen & inside], ys[seen & inside]] = True
    return mask


# --- caption --------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _wrap(text: str, font, width: int) -> list[str]:
    lines = []
    for paragraph in text.split("\n"):
        words, line = paragraph.split(" "), ""
        for word in words:
            trial = f"{line} {word}" if line else word
            if line and font.getlength(trial) > width:
                lines.append(line)
                line = word
            else:
                line = trial
        lines.append(line)
    return lines


def _caption_strip(caption: str | Sequence[str], width: int, tile: int) -> np.ndarray:
    text = caption if isinstance(caption, str) else "\n".join(caption)
    size = max(12, round(tile * 0.45))
    font, pad = _font(size), max(3, size // 3)
    lines = _wrap(text, font, width - 2 * pad)
    line_height = round(size * 1.3)
    strip = Image.new("RGB", (width, 2 * pad + line_height * len(lines)), CAPTION_BG)
    draw = ImageDraw.Draw(strip)
    for i, line in enumerate(lines):
        draw.text((pad, pad + i * line_height), line, fill=CAPTION_FG, font=font)
    return np.asarray(strip, np.uint8)


def episode_caption(
    state: EnvState,
    params: EnvParams | None = None,
    *,
    action: int | None = None,
    reward: float | None = None,
    mission: str | None = None,
    note: str | None = None,
) -> list[str]:
    """Caption lines for one frame: the mission, the current subtask (when `mission` names a
    different overall task, as in hierarchical execution), step, last action and reward.
    `state` is one env."""
    params = EnvParams() if params is None else params
    subtask = MISSIONS[int(np.asarray(state.mission_id))]
    lines = [f"mission: {mission or subtask}"]
    if mission is not None and mission != subtask:
        lines.append(f"subtask: {subtask}")
    status = f"step {int(np.asarray(state.step_count))}/{params.max_steps}"
    if action is not None:
        status += f"   action: {ACTION_NAMES[int(action)]}"
    if reward is not None:
        status += f"   reward: {float(reward):.2f}"
    lines.append(status)
    if note:
        lines.append(note)
    return lines


# --- the frame ------------------------------------------------------------------------------


def render(
    state: EnvState,
    params: EnvParams | None = None,
    tile: int = 32,
    highlight: bool = True,
    caption: str | Sequence[str] | None = None,
    index=None,
) -> np.ndarray:
    """A top-down picture of one env: (11 * tile + caption height, 11 * tile, 3) uint8.

    state: one env's `EnvState`, or a batched one with `index` choosing the env (an int,
        or a tuple for several batch dimensions).
    params: the env's parameters; only `see_through_walls` matters (which view cells are
        shaded). Defaults to `EnvParams()`.
    highlight: shade the cells in the agent's view.
    caption: text (a string, newlines allowed, or a list of lines) for a strip below the
        grid; long lines wrap. `episode_caption` builds the usual one.
    """
    if not isinstance(tile, int) or tile < MIN_TILE:
        raise ValueError(f"tile must be an integer of at least {MIN_TILE} pixels, got {tile!r}")
    state = _one_env(state, index)
    grid = np.asarray(state.grid).astype(int)
    agent = (int(state.agent_pos[0]), int(state.agent_pos[1]))
    agent_dir = int(state.agent_dir)
    carrying = (int(state.carrying[0]), int(state.carrying[1]))
    lit = visible_cells(state, params) if highlight else np.zeros((GRID_SIZE, GRID_SIZE), bool)

    img = np.zeros((GRID_SIZE * tile, GRID_SIZE * tile, 3), np.uint8)
    for x in range(GRID_SIZE):
        for y in range(GRID_SIZE):
            here = (x, y) == agent
            img[y * tile : (y + 1) * tile, x * tile : (x + 1) * tile] = _tile(
                tuple(grid[x, y]),
                agent_dir if here else None,
                carrying if here else (0, 0),
                bool(lit[x, y]),
                tile,
            )
    if caption is not None:
        img = np.concatenate([img, _caption_strip(caption, img.shape[1], tile)], axis=0)
    return img


# --- movies ---------------------------------------------------------------------------------


def write_gif(path, frames: Sequence[np.ndarray], frame_ms: int = 200, last_frame_ms: int = 1500) -> int:
    """Write `render` frames as a looping GIF at `path` (its folder is made); returns the frame count.

    Captions differ in line count (the last frame usually says how the episode ended), so each
    frame is extended with the caption background to the tallest; the last frame is held for
    `last_frame_ms` so it can be read.
    """
    height = max(f.shape[0] for f in frames)
    movie = np.empty((len(frames), height, frames[0].shape[1], 3), np.uint8)
    movie[:] = CAPTION_BG
    for i, frame in enumerate(frames):
        movie[i, : frame.shape[0]] = frame
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, movie, duration=[frame_ms] * (len(frames) - 1) + [last_frame_ms], loop=0)
    return len(frames)
