"""`python -m jaxgrid`: look at the world.

    python -m jaxgrid                      # the quick-start demo: out/scene.png and out/episode.gif
    python -m jaxgrid scene --out scene.png [--task T] [--seed S] [--rooms N ...]
    python -m jaxgrid episode --out episode.gif [--task T] [--seed S] [--steps N] [--policy random|MOD:FN]

`scene` writes a picture of a generated layout and prints its scene text (the planner's
input). `episode` runs one episode and writes it as a GIF, captioned with the mission,
step, action and reward. A policy other than `random` is "pkg.mod:function" (or
"path/to/file.py:function") taking (key, obs) -> action, where obs is one env's
`jaxgrid.Observation` (not frame-stacked).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

import imageio.v3 as iio
import jax

from jaxgrid.constants import DONE, NUM_ACTIONS
from jaxgrid.env import reset, step
from jaxgrid.missions import MISSIONS
from jaxgrid.params import TASKS, EnvParams, params_for_task
from jaxgrid.render import MIN_TILE, episode_caption, render, write_gif
from jaxgrid.scene import describe

COMMANDS = ("demo", "scene", "episode")
GIF_FRAME_MS = 200
GIF_LAST_FRAME_MS = 1500  # hold the end of the episode so it can be read


class PolicyError(ValueError):
    """A --policy that cannot be loaded or returned an unusable action."""


# --- argument types: checked once here, at the edge -----------------------------------------


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be an integer, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2**32), got {value}")
    return value


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _tile(text: str) -> int:
    value = _positive(text)
    if value < MIN_TILE:
        raise argparse.ArgumentTypeError(f"tile must be at least {MIN_TILE} pixels, got {value}")
    return value


def _build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The top-level parser and each command's parser (for errors that name the command)."""
    world = argparse.ArgumentParser(add_help=False)
    group = world.add_argument_group("world")
    group.add_argument("--task", choices=TASKS, default="complex",
                       help="which training task's world (default: complex)")
    group.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the layout (and the random policy)")
    group.add_argument("--rooms", type=int, nargs="+", choices=(1, 2, 3, 4), metavar="N",
                       help="room counts to draw from (default: the task's, 2 3 4)")
    group.add_argument("--occlusion", action="store_true",
                       help="MiniGrid's occluded view (see_through_walls=False); shading shows what the agent sees")
    group.add_argument("--tile", type=_tile, default=32, help="pixels per grid cell (default: 32)")
    group.add_argument("--no-highlight", action="store_true", help="do not shade the agent's view")

    episode = argparse.ArgumentParser(add_help=False)
    group = episode.add_argument_group("episode")
    group.add_argument("--steps", type=_positive, default=None,
                       help="stop after this many steps (default: the episode's max_steps)")
    group.add_argument("--policy", default="random",
                       help="'random' (uniform over the six actions other than done, which would end a training "
                            "episode at once) or 'pkg.mod:function' / 'file.py:function' taking (key, obs) -> action")

    parser = argparse.ArgumentParser(prog="python -m jaxgrid", description=__doc__.strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="With no command, runs `demo`.")
    sub = parser.add_subparsers(dest="command", metavar="{demo,scene,episode}")
    demo = sub.add_parser("demo", parents=[world, episode], help="write out/scene.png and out/episode.gif")
    demo.add_argument("--out-dir", type=Path, default=Path("out"), help="where to write (default: ./out)")
    scene = sub.add_parser("scene", parents=[world], help="a PNG of one generated scene, and its text")
    scene.add_argument("--out", type=Path, default=Path("out/scene.png"), help="PNG path (default: out/scene.png)")
    run = sub.add_parser("episode", parents=[world, episode], help="a GIF of one episode")
    run.add_argument("--out", type=Path, default=Path("out/episode.gif"), help="GIF path (default: out/episode.gif)")
    return parser, {"demo": demo, "scene": scene, "episode": run}


def _params(args: argparse.Namespace, parser: argparse.ArgumentParser) -> EnvParams:
    overrides = {"see_through_walls": not args.occlusion}
    if args.rooms:
        overrides["room_counts"] = tuple(sorted(set(args.rooms)))
    try:
        return params_for_task(args.task, **overrides)
    except ValueError as err:
        parser.error(str(err))


# --- policies ---------------------------------------------------------------------------------


def load_policy(spec: str) -> Callable:
    """'random', 'pkg.mod:function' or 'path/to/file.py:function' -> a (key, obs) -> action callable."""
    if spec == "random":
        return random_policy
    module_name, sep, attr = spec.rpartition(":")
    if not sep or not module_name or not attr:
        raise PolicyError(f"--policy must be 'random' or 'module:function' (e.g. 'mypkg.policies:act'), got {spec!r}")
    try:
        if module_name.endswith(".py"):
            path = Path(module_name)
            if not path.is_file():
                raise FileNotFoundError(f"no such file: {path}")
            loader_spec = importlib.util.spec_from_file_location(path.stem, path)
            module = importlib.util.module_from_spec(loader_spec)
            loader_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except Exception as err:  # the user's module: report whatever stopped it from importing
        raise PolicyError(f"--policy {spec!r}: cannot import {module_name!r}: {type(err).__name__}: {err}") from err
    policy = getattr(module, attr, None)
    if policy is None:
        raise PolicyError(f"--policy {spec!r}: module {module_name!r} has no attribute {attr!r}")
    if not callable(policy):
        raise PolicyError(f"--policy {spec!r}: {attr!r} is a {type(policy).__name__}, not a function")
    return policy


def random_policy(key, obs):
    """Uniform over left, right, forward, pickup, drop and toggle."""
    del obs
    return jax.random.randint(key, (), 0, DONE)


def _action(value, spec: str) -> int:
    try:
        action = int(value)
    except (TypeError, ValueError):
        raise PolicyError(f"--policy {spec!r} returned {value!r}, not an integer action") from None
    if not 0 <= action < NUM_ACTIONS:
        raise PolicyError(f"--policy {spec!r} returned action {action}, outside 0..{NUM_ACTIONS - 1}")
    return action


# --- the commands -----------------------------------------------------------------------------


def write_scene(path: Path, params: EnvParams, seed: int, tile: int = 32, highlight: bool = True) -> str:
    """Generate the layout of `seed`, write its picture to `path` and return its scene text."""
    state, _ = jax.jit(reset)(jax.random.key(seed), params)
    caption = [f"mission: {MISSIONS[int(state.mission_id)]}", f"seed {seed}, {int(state.n_rooms)} room{'s' if int(state.n_rooms) > 1 else ''}"]
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, render(state, params, tile=tile, highlight=highlight, caption=caption))
    return describe(state)


def write_episode(path: Path, params: EnvParams, seed: int, policy: Callable, policy_spec: str = "random",
                  steps: int | None = None, tile: int = 32, highlight: bool = True) -> dict:
    """Run one episode of the layout of `seed` under `policy`, write it as a GIF, and return a summary."""
    steps = params.max_steps if steps is None else steps
    layout_key = jax.random.key(seed)  # the same layout `write_scene` draws for this seed
    state, obs = jax.jit(reset)(layout_key, params)
    key = jax.random.fold_in(layout_key, 1)  # the policy's stream
    step_fn = jax.jit(step)
    frames = [render(state, params, tile=tile, highlight=highlight, caption=episode_caption(state, params))]
    total, outcome = 0.0, f"stopped after {steps} steps"
    for _ in range(steps):
        key, policy_key, step_key = jax.random.split(key, 3)
        action = _action(policy(policy_key, obs), policy_spec)
        state, obs, reward, terminated, truncated, info = step_fn(step_key, state, action, params)
        total += float(reward)
        if bool(info["reached_goal"]):
            outcome = "reached the goal"
        elif bool(terminated):
            outcome = "ended by done"
        elif bool(truncated):
            outcome = "truncated"
        over = bool(terminated) or bool(truncated)
        note = f"episode over: {outcome}, return {total:.2f}" if over else None
        caption = episode_caption(state, params, action=action, reward=float(reward), note=note)
        frames.append(render(state, params, tile=tile, highlight=highlight, caption=caption))
        if over:
            break
    write_gif(path, frames, GIF_FRAME_MS, GIF_LAST_FRAME_MS)
    return {"frames": len(frames), "steps": len(frames) - 1, "return": total, "outcome": outcome}


def _report_episode(path: Path, summary: dict) -> None:
    print(f"wrote {path} ({summary['frames']} frames; {summary['outcome']}, return {summary['return']:.2f})")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv.insert(0, "demo")
    parser, commands = _build_parser()
    args = parser.parse_args(argv)
    command_parser = commands[args.command]
    params = _params(args, command_parser)
    highlight = not args.no_highlight
    policy = None
    if args.command in ("demo", "episode"):
        try:
            policy = load_policy(args.policy)  # before any JAX work, so a typo fails at once
        except PolicyError as err:
            command_parser.error(str(err))

    try:
        if args.command in ("demo", "scene"):
            out = args.out_dir / "scene.png" if args.command == "demo" else args.out
            print(write_scene(out, params, args.seed, tile=args.tile, highlight=highlight))
            print(f"wrote {out}")
        if args.command in ("demo", "episode"):
            out = args.out_dir / "episode.gif" if args.command == "demo" else args.out
            summary = write_episode(out, params, args.seed, policy, args.policy, steps=args.steps, tile=args.tile,
                                    highlight=highlight)
            _report_episode(out, summary)
    except PolicyError as err:
        print(f"python -m jaxgrid: error: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"python -m jaxgrid: error: cannot write output: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
