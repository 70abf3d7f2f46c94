"""The planner fine-tune's data: generated complex scenes labelled by the symbolic planner, as token ids.

Scenes come from jaxgrid's generator (1-4 rooms, locked doors, keys in boxes, decoy doors; "go to
goal" worlds and worlds of every subtask kind), labelled by `planner.symbolic.shortest_plan`, with
one-step scenes kept at a chosen share (the generator makes ~80% of them). Texts equal to a paper
scene or to benchmarks/planner.py's generated set (seed 0) are never drawn. Examples are the
backend's compact prompt (llama.cpp's tokenizer) and the plan's tokens, padded into few shapes.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

SEQ_MULTIPLE, ANSWER_MULTIPLE = 32, 16
BENCHMARK_SEED, BENCHMARK_SCENES = 0, 1000  # benchmarks/planner.py's generated set (seed 0): never trained on
GENERATOR_BATCH = 2000  # scenes drawn per generator call while filling the shares


def world_params(main_rooms: tuple[int, ...] | None = None, main_p_locked: float | None = None) -> dict:
    """The worlds scenes come from: go-to-goal complex missions with decoy doors ("goal"), every subtask kind
    behind locked doors ("kinds"), and the main job's own world ("main": complex missions, no decoys), drawn
    from `main_rooms` room counts with doors locked with probability `main_p_locked` (None: the main job's own,
    2-4 rooms, 0.5)."""
    import jaxgrid

    main = {} if main_rooms is None else dict(room_counts=tuple(main_rooms))
    if main_p_locked is not None:
        main["p_locked"] = float(main_p_locked)
    return dict(goal=jaxgrid.params_for_task("complex", room_counts=(1, 2, 3, 4), decoy_doors=True),
                kinds=jaxgrid.EnvParams(room_counts=(1, 2, 3, 4), all_doors_open=False, decoy_doors=True),
                main=jaxgrid.params_for_task("complex", **main))  # fmt: skip


# each world's generator seeds: the first two as before "main" existed, so older runs draw the same scenes
WORLD_SEED_OFFSET = dict(goal=0, kinds=1, main=500_000)


def generated_scenes(params, seed: int, n: int) -> list:
    """The first `n` scenes (`jaxgrid.scene.Scene`) the generator makes from `PRNGKey(seed)` split n ways."""
    import jaxgrid
    from jaxgrid.scene import scene_from_state

    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    states = jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda k: jaxgrid.generate(k, params)))(keys))
    return [scene_from_state(jax.tree.map(lambda x: x[i], states)) for i in range(n)]


def excluded_texts() -> set[str]:
    """Canonical texts never trained on: the paper's scenes and benchmarks/planner.py's generated set."""
    import jaxgrid
    from jaxgrid.scene import scene_text
    from planner.paper import paper_scenes
    from planner.scene_io import canonical_text

    out = {canonical_text(p.text) for p in paper_scenes()}
    bench = generated_scenes(jaxgrid.params_for_task("complex"), BENCHMARK_SEED, BENCHMARK_SCENES)
    return out | {canonical_text(scene_text(s)) for s in bench}


LONG_PLAN = 5  # plans of this many steps or more are "long" (labelled_scenes' long_share)
CLUTTER_MAX = 3  # distractor objects added to a cluttered scene: 1 to this many


def with_clutter(scene, rng: np.random.Generator):
    """`scene` with 1-`CLUTTER_MAX` distractor objects in random rooms and list positions: balls, and keys and boxes in
    colours no door has (so no key opens anything and no box can be read as holding one; the shortest plan stays
    the same). The generator adds few random objects to rooms that hold keys or the goal; the paper's scenes have more."""
    from jaxgrid.constants import COLOURS

    present = {item for items in scene.objects.values() for item in items} | {scene.carrying}
    door_colours = {d.colour for d in scene.doors} | {item.split()[0] for item in present if item and item.endswith(" door")}
    candidates = [f"{c} ball" for c in COLOURS] + [f"{c} {t}" for c in COLOURS if c not in door_colours for t in ("key", "box")]
    candidates = [item for item in candidates if item not in present]
    objects = {room: list(scene.objects.get(room, ())) for room in scene.rooms}
    for item in rng.permutation(candidates)[: rng.integers(1, CLUTTER_MAX + 1)]:
        room = scene.rooms[rng.integers(len(scene.rooms))]
        objects[room].insert(rng.integers(len(objects[room]) + 1), str(item))
    return dataclasses.replace(scene, objects={room: tuple(items) for room, items in objects.items()})


def labelled_scenes(n: int, seed: int, one_step_share: float, all_kinds_share: float, exclude: set[str],
                    main_share: float = 0.0, main_rooms: tuple[int, ...] | None = None,
                    main_p_locked: float | None = None, clutter_share: float = 0.0,
                    long_share: float = 0.0) -> list[tuple[str, tuple]]:  # fmt: skip
    """`n` distinct (scene text, shortest plan) pairs, with the asked shares of one-step plans, of any-subtask
    worlds, and of the go-to-goal scenes that come from the main job's world (`main_rooms`, `main_p_locked`: see
    world_params); go-to-goal scenes get distractor objects (`with_clutter`) with probability `clutter_share`;
    `long_share` of the main world's multi-step scenes have plans of at least `LONG_PLAN` steps (the generator
    makes few); texts in `exclude` are skipped (and every chosen text is added to it)."""
    from jaxgrid.scene import scene_text
    from planner.scene_io import canonical_text
    from planner.symbolic import shortest_plan

    worlds = world_params(main_rooms, main_p_locked)
    n_kinds = round(n * all_kinds_share)
    n_main = round((n - n_kinds) * main_share)
    want = {}
    for world, count in (("kinds", n_kinds), ("goal", n - n_kinds - n_main), ("main", n_main)):
        one = round(count * one_step_share)
        n_long = round((count - one) * long_share) if world == "main" else 0
        want[world, "one"], want[world, "multi"], want[world, "long"] = one, count - one - n_long, n_long
    got = {k: [] for k in want}
    rounds = 0
    while any(len(got[k]) < want[k] for k in want):
        for world in ("goal", "kinds", "main"):
            if all(len(got[k]) >= want[k] for k in want if k[0] == world):
                continue
            offset = WORLD_SEED_OFFSET[world] + rounds * (1 if world == "main" else 2)
            clutter_rng = np.random.default_rng((seed, offset))
            for scene in generated_scenes(worlds[world], seed * 1_000_003 + offset, GENERATOR_BATCH):
                plan = shortest_plan(scene)
                if world != "kinds" and clutter_share > 0 and clutter_rng.random() < clutter_share:
                    cluttered = with_clutter(scene, clutter_rng)
                    scene = cluttered if shortest_plan(cluttered) == plan else scene
                if plan is None:
                    continue
                long = want[world, "long"] > 0 and len(plan) >= LONG_PLAN
                bucket = (world, "one" if len(plan) == 1 else "long" if long else "multi")
                if len(got[bucket]) >= want[bucket]:
                    continue
                text = scene_text(scene)
                key = canonical_text(text)
                if key in exclude:
                    continue
                exclude.add(key)
                got[bucket].append((text, plan))
        rounds += 1
        if rounds > 200:
            raise RuntimeError(f"could not draw {n} distinct scenes with these shares")
    out = [pair for k in want for pair in got[k]]
    order = np.random.default_rng(seed).permutation(len(out))
    return [out[i] for i in order]


@dataclasses.dataclass(frozen=True)
class Encoded:
    """One example as token ids: the prompt (compact chat) and the answer (plan lines + end of turn)."""

    prompt: tuple[int, ...]
    answer: tuple[int, ...]
    steps: int


def encode(tok, text: str, plan: tuple, answer_format: str = "plan", scene_format: str = "text") -> Encoded:
    """The example of (scene text, plan); `answer_format` "reach" puts the reach line (planner/reach.py) before the plan,
    `scene_format` is how the prompt writes the scene (planner.prompt.SCENE_FORMATS)."""
    from planner.llama import chat_tokens
    from planner.prompt import compact_messages
    from planner.reach import format_answer
    from planner.scene_io import parse_scene

    prompt = chat_tokens(tok, compact_messages(text, scene_format))
    answer_text = format_answer(parse_scene(text), plan, answer_format)
    answer = tok.tokenize(answer_text.encode("utf-8"), add_bos=False, special=False) + [tok.token_eos()]
    return Encoded(tuple(prompt), tuple(answer), len(plan))


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def pad_batch(examples: list[Encoded], batch_size: int) -> dict:
    """Arrays of one batch, right-padded: tokens (B, T) (prompt + answer), `where` (B, A) the positions whose
    next-token logits are scored, `target` (B, A), `mask` (B, A); T and A rounded up to fixed multiples.
    A short last batch is filled with masked copies of its first example (the shape stays a bucket's)."""
    lengths = [len(e.prompt) + len(e.answer) for e in examples]
    t = _round_up(max(lengths), SEQ_MULTIPLE)
    a = _round_up(max(len(e.answer) for e in examples), ANSWER_MULTIPLE)
    tokens = np.zeros((batch_size, t), np.int32)
    where = np.zeros((batch_size, a), np.int32)
    target = np.zeros((batch_size, a), np.int32)
    mask = np.zeros((batch_size, a), np.float32)
    for row in range(batch_size):
        e = examples[row] if row < len(examples) else examples[0]
        seq = e.prompt + e.answer
        tokens[row, : len(seq)] = seq
        n = len(e.answer)
        where[row, :n] = np.arange(len(e.prompt) - 1, len(e.prompt) - 1 + n)
        target[row, :n] = e.answer
        mask[row, :n] = 1.0 if row < len(examples) else 0.0
    return dict(tokens=tokens, where=where, target=target, mask=mask)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """Example indices of one epoch's batches: a fresh shuffle, each chunk of 16 batches sorted by index
    length order later (`length_sorted`), so a batch holds examples of similar length."""
    order = np.random.default_rng([seed, epoch]).permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


def length_sorted(batches: list[np.ndarray], lengths: np.ndarray, batch_size: int, chunk: int = 16) -> list[np.ndarray]:
    """Within every run of `chunk` batches, regroup the examples by length (less padding, same examples
    per step), keeping the chunks' order so the schedule stays a function of the seed."""
    out = []
    for i in range(0, len(batches), chunk):
        ids = np.concatenate(batches[i : i + chunk])
        ids = ids[np.argsort(lengths[ids], kind="stable")]
        out += [ids[j : j + batch_size] for j in range(0, len(ids), batch_size)]
    return out
