"""Is the decoder what limits the fine-tuned planner? Three decodings of one adapter on the same scenes.

    python benchmarks/planner_decoding.py                        # the committed adapter, 300 generated scenes
    python benchmarks/planner_decoding.py --adapter PATH --scenes 50 --votes 3 --json out.json

Every row decodes the `present` language (the grammar that only spells), no repair, 1 thread, on
benchmarks/planner.py's generated scenes, and counts plans valid and shortest at the first try:
- greedy: the token-trie `choices` decoder the planner runs (planner/llama.py);
- likeliest: the plan of the same language whose whole answer (every token, the end of text too) has
  the highest summed log-probability, by best-first (uniform-cost) search over the language's tokens:
  log-probabilities are <= 0, so the first complete answer off the queue is the likeliest of all;
- vote K: the greedy plans of the scene and of K-1 copies with its colours permuted (colours are labels
  here, no rule depends on which is which, so a copy's shortest plan is the original's, recoloured),
  mapped back; the plan most copies give wins, ties to the original's.
If neither search nor vote moves the count, the misses are in the model's probabilities, not in how
they are read. Plan adapters only (a reach adapter's line is not searched).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import heapq
import os
import random
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from benchmarks.planner import generated_cases, percentile  # noqa: E402
from benchmarks.records import write_json  # noqa: E402
from jaxgrid.constants import COLOURS  # noqa: E402
from jaxgrid.scene import Door, Scene, scene_text  # noqa: E402
from planner.decoding import DecodeConfig, language_for  # noqa: E402
from planner.verify import verify  # noqa: E402

DECODE = DecodeConfig(mode="grammar", grammar_steps="present", repairs=0)


# --- colour permutations ----------------------------------------------------------------------


def recolour(words: str, mapping: dict[str, str]) -> str:
    return " ".join(mapping.get(word, word) for word in words.split())


def recoloured(scene: Scene, mapping: dict[str, str]) -> Scene:
    """The scene with every colour word replaced by `mapping`'s (a permutation of COLOURS)."""
    return dataclasses.replace(
        scene,
        doors=tuple(Door(d.rooms, mapping[d.colour], d.locked) for d in scene.doors),
        objects={room: tuple(recolour(item, mapping) for item in items) for room, items in scene.objects.items()},
        mission=recolour(scene.mission, mapping),
        box_contents={mapping[colour]: kind for colour, kind in scene.box_contents.items()},
        carrying=recolour(scene.carrying, mapping) if scene.carrying else None,
    )


def colour_permutations(k: int, rng: random.Random) -> list[dict[str, str]]:
    """The identity and k - 1 random permutations of COLOURS."""
    out = [dict(zip(COLOURS, COLOURS))]
    for _ in range(k - 1):
        shuffled = list(COLOURS)
        rng.shuffle(shuffled)
        out.append(dict(zip(COLOURS, shuffled)))
    return out


def majority(plans: list) -> tuple | None:
    """The plan most often in `plans`; among equally frequent ones, the earliest."""
    counts = collections.Counter(plans)
    top = max(counts.values())
    return next(plan for plan in plans if counts[plan] == top)


# --- the likeliest answer -----------------------------------------------------------------------


def likeliest(root, options, next_logprobs, max_expansions: int = 400):
    """(text, summed log-probability, expansions) of the likeliest answer of a choice graph, or None when
    `max_expansions` model calls did not find it.

    `options(state)` maps each token string that may follow in `state` to (its text, the next state or None
    where the answer ends); each state's strings must be prefix-free. `next_logprobs(tokens)` is the log-softmax
    of the token after the answer `tokens`. Uniform-cost search over token prefixes: one model call per prefix
    taken off the queue, and none for a string's last token's successors once it is complete."""
    heap = [(0.0, 0, (), root, tuple(options(root)), 0, "")]
    pushed = expansions = 0
    while heap:
        cost, _, answer, state, alive, pos, text = heapq.heappop(heap)
        if any(len(option) == pos for option in alive):
            if len(alive) > 1:
                raise ValueError(f"the options of state {state!r} are not prefix-free")
            piece, nxt = options(state)[alive[0]]
            if nxt is None:
                return text + piece, -cost, expansions
            pushed += 1
            heapq.heappush(heap, (cost, pushed, answer, nxt, tuple(options(nxt)), 0, text + piece))
            continue
        if expansions == max_expansions:
            return None
        expansions += 1
        logprobs = next_logprobs(answer)
        for head in sorted({option[pos] for option in alive}):
            pushed += 1
            child = tuple(option for option in alive if option[pos] == head)
            heapq.heappush(heap, (cost - float(logprobs[head]), pushed, answer + (head,), state, child, pos + 1, text))
    return None


def plan_graph(planner, language):
    """(root, options) of a plan language (planner/grammar.py) in the token strings the choices decoder uses."""

    def options(index):
        return {tokens: (f"{language.nodes[index].number}. {step}" + ("\n" if nxt is not None else ""), nxt)
                for tokens, (step, nxt) in planner.line_options(language, index).items()}  # fmt: skip

    return 0, options


def llama_logprobs(planner, prompt: list[int]):
    """`next_logprobs` over the planner's llama.cpp context, which holds the last answer asked about: each call
    evaluates only the tokens past the longest prefix the context already holds (at least the last one)."""
    llm = planner.llm

    def next_logprobs(answer: tuple[int, ...]) -> np.ndarray:
        seq = list(prompt) + list(answer)
        held = llm.input_ids[: llm.n_tokens]
        same = 0
        while same < min(len(held), len(seq) - 1) and held[same] == seq[same]:
            same += 1
        llm.n_tokens = same
        llm.eval(seq[same:])
        logits = np.asarray(planner._last_logits(), dtype=np.float64)
        top = logits.max()
        return logits - (top + np.log(np.exp(logits - top).sum()))

    return next_logprobs


# --- rows ----------------------------------------------------------------------------------------


def shortest_ok(steps, case) -> bool:
    return steps is not None and verify(steps, case.truth).ok and len(steps) <= len(case.reference)


def row_record(name: str, cases, oks, seconds, **extra) -> dict:
    multi = [ok for case, ok in zip(cases, oks) if len(case.reference) > 1]
    return dict(decoding=name, scenes=len(cases), first_try_shortest=sum(oks), multi_step_scenes=len(multi),
                multi_step_shortest=sum(multi), median_s=statistics.median(seconds),
                p90_s=percentile(seconds, 0.9), **extra)  # fmt: skip


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def greedy_row(planner, cases) -> dict:
    results = [timed(lambda c=c: planner.plan(c.text).steps) for c in cases]
    return row_record("greedy", cases, [shortest_ok(s, c) for (s, _), c in zip(results, cases)], [t for _, t in results])


def likeliest_row(planner, cases, max_expansions: int) -> dict:
    from planner.base import parse_plan

    oks, seconds, expansions, exhausted = [], [], [], 0
    for case in cases:
        start = time.perf_counter()
        planner._rewind()
        root, options = plan_graph(planner, language_for(case.text, DECODE))
        found = likeliest(root, options, llama_logprobs(planner, planner.tokens(planner.prompt(case.text))), max_expansions)
        seconds.append(time.perf_counter() - start)
        exhausted += found is None
        expansions.append(found[2] if found else max_expansions)
        oks.append(found is not None and shortest_ok(parse_plan(found[0]), case))
    return row_record("likeliest", cases, oks, seconds, search_exhausted=exhausted,
                      median_model_calls=statistics.median(expansions))  # fmt: skip


def vote_row(planner, cases, votes: int, seed: int) -> dict:
    rng = random.Random(seed)
    oks, seconds = [], []
    for case in cases:
        start = time.perf_counter()
        plans = []
        for mapping in colour_permutations(votes, rng):
            inverse = {new: old for old, new in mapping.items()}
            steps = planner.plan(scene_text(recoloured(case.truth, mapping))).steps
            plans.append(tuple(recolour(step, inverse) for step in steps) if steps else None)
        seconds.append(time.perf_counter() - start)
        oks.append(shortest_ok(majority(plans), case))
    return row_record(f"vote {votes}", cases, oks, seconds)


HEADER = f"{'decoding':10} {'scenes':>6} {'shortest, first try':>20} {'multi-step':>11} {'median s':>9} {'p90 s':>6}"


def print_row(r: dict) -> None:
    multi = f"{r['multi_step_shortest']}/{r['multi_step_scenes']}"
    print(f"{r['decoding']:10} {r['scenes']:6d} {r['first_try_shortest']:20d} {multi:>11} {r['median_s']:9.2f} "
          f"{r['p90_s']:6.2f}", flush=True)  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--adapter", default="default",
                        help="GGUF LoRA adapter of the embedded model (default: the committed one)")
    parser.add_argument("--scenes", type=int, default=300, help="generated scenes (benchmarks/planner.py's, seed 0)")
    parser.add_argument("--votes", type=int, default=5, help="copies in the vote row, the scene included (0: no vote row)")
    parser.add_argument("--max-expansions", type=int, default=400,
                        help="model calls the likeliest search may spend per scene")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", metavar="PATH", help="write one record per row")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.votes < 0 or args.max_expansions < 1 or args.threads < 1:
        print("benchmarks/planner_decoding.py: error: --scenes, --max-expansions and --threads must be at least 1, "
              "--votes at least 0", file=sys.stderr)  # fmt: skip
        return 2
    from planner.llama import LlamaConfig, LlamaCppPlanner
    from planner.models import ModelError

    try:
        config = LlamaConfig(adapter=args.adapter, n_threads=args.threads, decoder="choices", decode=DECODE)
        planner = LlamaCppPlanner(config)
    except ModelError as err:
        print(f"benchmarks/planner_decoding.py: error: {err}", file=sys.stderr)
        return 2
    if planner.answer_format != "plan":
        print(f"benchmarks/planner_decoding.py: error: the adapter writes a {planner.answer_format} line first; "
              "only plan adapters are searched", file=sys.stderr)  # fmt: skip
        return 2
    cases = generated_cases(args.scenes, 0)
    print(f"# {planner.model_label}, {len(cases)} generated scenes, `present`, no repair, {args.threads} thread(s), "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)  # fmt: skip
    planner.warm_up()
    rows = [lambda: greedy_row(planner, cases), lambda: likeliest_row(planner, cases, args.max_expansions)]
    if args.votes > 1:
        rows.append(lambda: vote_row(planner, cases, args.votes, seed=0))
    print(HEADER, flush=True)
    records = []
    for row in rows:  # each row printed as it ends (the vote row takes `--votes` times the greedy one's time)
        records.append(dict(row(), adapter=planner.model_label))
        print_row(records[-1])
    if args.json:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
