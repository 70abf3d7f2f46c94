"""Planner benchmark: the paper's Table 6 beside ours, plus generated complex scenes.

    python benchmarks/planner.py                      # paper scenes + 300 generated scenes (tens of minutes on 2 cores)
    python benchmarks/planner.py --quick              # paper scenes + 40 generated, fewer rows (a few minutes)
    python benchmarks/planner.py --model qwen3.gguf   # adds a user GGUF as more rows
    python benchmarks/planner.py --adapter none default  # the embedded model without and with its LoRA adapter
    python benchmarks/planner.py --json out.json      # one record per table row

Scene sets: "paper" is the original's 15 prompt-test scenes (planner/data/paper; the
paper scored the first 14 by hand: "same or comparable response"); "generated" is
complex scenes from jaxgrid's generator (2-4 rooms, go to goal, doors locked with
p=0.5, keys boxed with p=0.5) with the symbolic planner's plan on the true scene
(box contents known) as the reference. Plans are verified against the true scene.

Per row: exact match (paper), valid, valid and shortest, invalid with reason counts,
the path of every plan (LLM first try, repaired, fallback, failed), the fallback rate,
latency median / p90 warm (system prompt already in the KV cache) and cold (not), and
tokens generated, and for an adapter that writes a reach line first (planner/reach.py) how many of its
lines list exactly the rooms the robot can walk to. The plan cache is off: every plan is really decoded.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from benchmarks.records import write_json  # noqa: E402
from planner.decoding import DecodeConfig  # noqa: E402
from planner.paper import paper_scenes  # noqa: E402
from planner.reach import reachable_rooms, read_reach  # noqa: E402
from planner.symbolic import SymbolicPlanner, shortest_plan  # noqa: E402
from planner.verify import verify  # noqa: E402

PAPER_TABLE_6 = (  # (model, matches out of 14), SPEC Part B 8
    ("qwen3:30b", 14),
    ("gemma2:27b", 13),
    ("deepseek-r1:32b", 11),
    ("llama3:8b", 9),
)


@dataclass(frozen=True)
class Case:
    """One scene to plan: its text, the true scene (for verification) and the reference plan."""

    id: str
    text: str
    truth: object
    reference: tuple[str, ...]
    accepted: tuple[tuple[str, ...], ...]
    scored_by_paper: bool = False


def paper_cases() -> list[Case]:
    from planner.scene_io import parse_scene

    return [
        Case(p.id, p.text, parse_scene(p.text), p.expected, (p.expected,) + p.also_accepted, p.scored_by_paper)
        for p in paper_scenes()
    ]


def generated_cases(n: int, seed: int) -> list[Case]:
    """`n` complex scenes from jaxgrid's generator (needs jax)."""
    import jax
    import numpy as np

    import jaxgrid
    from jaxgrid.scene import scene_from_state, scene_text

    params = jaxgrid.params_for_task("complex")
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    states = jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda k: jaxgrid.generate(k, params)))(keys))
    cases = []
    for i in range(n):
        truth = scene_from_state(jax.tree.map(lambda x: x[i], states))
        reference = shortest_plan(truth)
        cases.append(Case(f"gen_{seed}_{i}", scene_text(truth), truth, reference, (reference,)))
    return cases


def percentile(values, q):
    if not values:
        return None
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def run_row(planner, cases: list[Case], label: dict, cold_cases: int = 0) -> dict:
    """Plan every case with `planner`; return the row's record."""
    reasons = collections.Counter()
    paths = collections.Counter()
    latencies, tokens, decided_latencies = [], [], []
    n_decided, decisions_known = 0, False
    n_valid = n_shortest = n_exact = n_exact14 = n_first_valid = n_first_shortest = 0
    multi = multi_shortest = 0
    by_length = collections.defaultdict(collections.Counter)  # reference plan length -> counts
    reach_lines = reach_right = 0  # answers of an adapter that writes a reach line first (planner/reach.py)
    for case in cases:
        result = planner.plan(case.text)
        listed = read_reach(result.raw_text or "")
        if listed is not None:
            reach_lines += 1
            reach_right += listed == reachable_rooms(case.truth)
        paths[result.path] += 1
        latencies.append(result.latency_s)
        tokens.append(result.tokens_generated)
        decisions_known |= result.llm_decisions is not None
        if result.llm_decisions:
            n_decided += 1
            decided_latencies.append(result.latency_s)
        if result.steps is None:
            reasons[result.failures[-1] if result.failures else "no_plan"] += 1
            ok = False
        else:
            check = verify(result.steps, case.truth)
            ok = check.ok
            if not ok:
                reasons[check.reason.value] += 1
        shortest = ok and len(result.steps) == len(case.reference)
        n_valid += ok
        n_shortest += shortest
        exact = result.steps in case.accepted
        n_exact += exact
        n_exact14 += exact and case.scored_by_paper
        first_try = result.path in ("llm_first_try", "symbolic")
        n_first_valid += ok and (first_try or result.failures[:1] == ("not_shortest",))
        n_first_shortest += shortest and first_try
        if len(case.reference) > 1:
            multi += 1
            multi_shortest += shortest
        by_length[len(case.reference)].update(scenes=1, valid_and_shortest=shortest, first_try_valid_and_shortest=shortest and first_try)
    cold = []
    if cold_cases and hasattr(planner, "forget_warm_state"):
        for case in cases[:cold_cases]:
            planner.forget_warm_state()
            start = time.perf_counter()
            planner.plan(case.text)
            cold.append(time.perf_counter() - start)
        planner.warm_up()
    n = len(cases)
    record = dict(label)
    record.update(
        n_scenes=n,
        exact=n_exact,
        exact_of_14_scored=n_exact14 if any(c.scored_by_paper for c in cases) else None,
        valid=n_valid,
        valid_and_shortest=n_shortest,
        valid_and_shortest_rate=n_shortest / n if n else None,
        multi_step_scenes=multi,
        multi_step_valid_and_shortest=multi_shortest,
        invalid=n - n_valid,
        invalid_reasons=dict(sorted(reasons.items())),
        paths=dict(sorted(paths.items())),
        first_try_valid=n_first_valid,
        first_try_valid_and_shortest=n_first_shortest,
        first_try_valid_and_shortest_rate=n_first_shortest / n if n else None,
        by_plan_length={str(k): {f: int(c[f]) for f in ("scenes", "valid_and_shortest", "first_try_valid_and_shortest")}
                        for k, c in sorted(by_length.items())},  # fmt: skip
        fallback_rate=paths.get("fallback", 0) / n if n else None,
        latency_median_warm_s=statistics.median(latencies) if latencies else None,
        latency_p90_warm_s=percentile(latencies, 0.9),
        latency_median_cold_s=statistics.median(cold) if cold else None,
        latency_p90_cold_s=percentile(cold, 0.9),
        cold_samples=len(cold),
        plans_with_llm_decisions=n_decided if decisions_known else None,
        latency_median_warm_when_llm_decided_s=statistics.median(decided_latencies) if decided_latencies else None,
        reach_lines=reach_lines,
        reach_lines_right=reach_right,
        tokens_generated_mean=statistics.mean(tokens) if tokens else None,
        tokens_generated_total=sum(tokens),
    )
    return record


def llm_rows(model: str | None, args, paper: list[Case], generated: list[Case], free_generated: list[Case],
             adapter: str | None = None) -> list[dict]:  # fmt: skip
    from planner.llama import LlamaConfig, LlamaCppPlanner

    base = LlamaCppPlanner(LlamaConfig(model=model, adapter=adapter, n_threads=args.threads, n_ctx=4096))
    start = time.perf_counter()
    base.warm_up()
    print(f"# {base.model_label}: load {base.load_s:.2f} s, system prompt {len(base._prefix)} tokens warmed in "
          f"{time.perf_counter() - start:.2f} s", flush=True)
    model_name = base.model_path.name
    configs = []
    for spec in args.rows:
        mode, steps, decoder = parse_row(spec)
        configs.append((mode, steps, decoder, free_generated if mode == "free" else generated))
    rows = []
    for mode, steps, decoder, gen_cases in configs:
        planner = base.with_decode(DecodeConfig(mode=mode, grammar_steps=steps, repairs=args.repairs))
        if decoder != "-":
            planner.config = dataclasses.replace(planner.config, decoder=decoder)
        for set_name, cases in (("paper", paper), ("generated", gen_cases)):
            if not cases:
                continue
            label = dict(backend="llama.cpp", model=model_name,
                         adapter=base.adapter_path.name if base.adapter_path is not None else None, mode=mode, grammar_steps=steps, decoder=decoder,
                         scene_set=set_name, threads=args.threads)
            row = run_row(planner, cases, label, cold_cases=args.cold if set_name == "paper" else 0)
            row["model_load_s"] = base.load_s
            rows.append(row)
            print_row(row)
    return rows


# The default rows: every grammar level once (with the fast decoder where rows would take long with GBNF),
# and the main rows - the world-following grammar, plain and verified - with both decoders.
DEFAULT_ROWS = (
    "free:none:-",
    "grammar:present:choices",
    "grammar:useful:choices",
    "grammar:valid:gbnf",
    "grammar:valid:choices",
    "verified:useful:choices",
    "verified:valid:gbnf",
    "verified:valid:choices",
)


def parse_row(spec: str) -> tuple[str, str, str]:
    """"mode:grammar_steps:decoder", e.g. "verified:valid:gbnf" (free mode: "free:none:-"); ValueError if malformed."""
    parts = spec.split(":")
    if len(parts) != 3:
        raise ValueError(f"--rows entry {spec!r} is not mode:grammar_steps:decoder")
    try:
        DecodeConfig(mode=parts[0], grammar_steps=parts[1])  # validates mode and steps
    except ValueError as err:
        raise ValueError(f"--rows entry {spec!r}: {err}") from None
    if parts[2] not in ("gbnf", "choices", "-"):
        raise ValueError(f"--rows entry {spec!r}: decoder must be gbnf, choices or -")
    return parts[0], parts[1], parts[2]


def check_args(args) -> None:
    """ValueError naming the option for a value no row could run with (before anything is loaded or decoded)."""
    for option in ("generated", "free_generated", "cold", "repairs"):
        if getattr(args, option) < 0:
            raise ValueError(f"--{option.replace('_', '-')} must be >= 0, got {getattr(args, option)}")
    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    for spec in args.rows:
        parse_row(spec)


def print_row(row: dict) -> None:
    n = row["n_scenes"]
    exact = f"{row['exact']:>2}/{n}" if row["scene_set"] == "paper" else "   -  "
    cold = f"{row['latency_median_cold_s']:.2f}" if row.get("latency_median_cold_s") is not None else "  - "
    paths = " ".join(f"{k}={v}" for k, v in row["paths"].items())
    decided = "-" if row.get("plans_with_llm_decisions") is None else str(row["plans_with_llm_decisions"])
    reasons = ",".join(f"{k}:{v}" for k, v in row["invalid_reasons"].items()) or "-"
    model = f"{row['model'][:7]}+lora" if row.get("adapter") else row["model"][:12]
    print(
        f"{model:12} {row['mode']:8} {row['grammar_steps']:7} {row.get('decoder', '-'):7} {row['scene_set']:9} {exact:>6} "
        f"{row['valid']:>4}/{n:<4} {row['valid_and_shortest']:>4}/{n:<4} "
        f"{row['multi_step_valid_and_shortest']:>3}/{row['multi_step_scenes']:<3} "
        f"{(row['fallback_rate'] or 0) * 100:5.1f}% {row['latency_median_warm_s']:6.2f} {row['latency_p90_warm_s']:6.2f} {cold:>6} "
        f"{row['tokens_generated_mean']:6.1f} {decided:>7}  {paths}  invalid: {reasons}",
        flush=True,
    )
    if row["scene_set"] != "paper":
        reach = f"; reach line right {row['reach_lines_right']}/{row['reach_lines']}" if row.get("reach_lines") else ""
        print(f"#   {row['scene_set']}: first try shortest {row['first_try_valid_and_shortest']}/{n}{reach}; by plan length (first try / all "
              "shortest / scenes): " + ", ".join(f"{k}: {c['first_try_valid_and_shortest']}/{c['valid_and_shortest']}/{c['scenes']}"
                                                for k, c in row["by_plan_length"].items()), flush=True)  # fmt: skip


HEADER = (
    f"{'model':12} {'mode':8} {'grammar':7} {'decoder':7} {'scenes':9} {'exact':>6} {'valid':>9} {'shortest':>9} "
    f"{'multi':>7} {'fallbk':>6} {'med_s':>6} {'p90_s':>6} {'cold_s':>6} {'tokens':>6} {'decided':>7}  paths  invalid reasons"
)


def print_table_6(rows: list[dict]) -> None:
    print("\nTable 6 (the paper's 14 scored scenes; the paper judged by hand, we count exact matches):")
    for model, score in PAPER_TABLE_6:
        print(f"  {model:44} {score:>2}/14   (paper, Ollama)")
    for row in rows:
        if row["scene_set"] == "paper":
            name = f"{row['model'][:20]}{'+lora' if row.get('adapter') else ''} {row['mode']}/{row['grammar_steps']}/{row.get('decoder', '-')}"
            first = row["first_try_valid"]
            print(f"  {name:44} {row['exact_of_14_scored']:>2}/14   (ours; {row['exact']}/15 all, "
                  f"{row['valid']}/15 valid, {first}/15 valid first try, fallback {row['paths'].get('fallback', 0)})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--generated", type=int, default=300, help="generated complex scenes (0 = none)")
    parser.add_argument("--free-generated", type=int, default=30, help="generated scenes for the slow free mode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", action="append", default=[], help="extra GGUF file (repeatable)")
    parser.add_argument("--no-embedded", action="store_true", help="skip the embedded SmolLM2 rows")
    parser.add_argument("--adapter", nargs="+", default=["default"], metavar="PATH|none|default",
                        help="the embedded model's rows once per adapter, e.g. 'none default' for base vs the committed "
                             "LoRA side by side (default: default; --model files run without one)")
    parser.add_argument("--rows", nargs="*", default=list(DEFAULT_ROWS), help="LLM rows as mode:grammar_steps:decoder")
    parser.add_argument("--repairs", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cold", type=int, default=3, help="paper scenes re-planned from a cold KV cache per row")
    parser.add_argument("--quick", action="store_true", help="40 generated scenes, 10 for free mode, fewer rows")
    parser.add_argument("--json", metavar="PATH", help="write one record per row")
    args = parser.parse_args(argv)
    if args.quick:
        args.generated, args.free_generated = min(args.generated, 40), min(args.free_generated, 10)
        args.rows, args.cold = ["free:none:-", "grammar:valid:gbnf", "verified:valid:gbnf", "verified:valid:choices"], 1

    try:
        check_args(args)
    except ValueError as err:
        print(f"benchmarks/planner.py: error: {err}", file=sys.stderr)
        return 2
    print(f"# planner benchmark on {platform.node()} ({os.cpu_count()} cores), threads={args.threads}, "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)
    paper = paper_cases()
    generated = generated_cases(args.generated, args.seed) if args.generated else []
    free_generated = generated[: args.free_generated]
    if generated:
        lengths = collections.Counter(len(c.reference) for c in generated)
        print(f"# generated scenes: {len(generated)}, reference plan lengths {dict(sorted(lengths.items()))}", flush=True)
    print(HEADER)
    rows = []
    for set_name, cases in (("paper", paper), ("generated", generated)):
        if cases:
            row = run_row(SymbolicPlanner(), cases, dict(backend="symbolic", model="symbolic", mode="symbolic",
                                                        grammar_steps="-", scene_set=set_name, threads=1))
            rows.append(row)
            print_row(row)
    runs = ([] if args.no_embedded else [(None, a) for a in args.adapter]) + [(m, "none") for m in args.model]
    for model, adapter in runs:
        try:
            rows += llm_rows(model, args, paper, generated, free_generated, adapter=adapter)
        except Exception as err:  # a user model that cannot load is reported, the rest still runs
            print(f"# model {model or 'embedded'}: {type(err).__name__}: {err}", flush=True)
    print_table_6(rows)
    if args.json:
        records = [dict(source="paper", backend="ollama", model=m, scene_set="paper", exact_of_14_scored=s)
                   for m, s in PAPER_TABLE_6] + [dict(source="ours", **row) for row in rows]
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
