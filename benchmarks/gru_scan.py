"""The mission GRU's recurrence with its runs of identity levels scanned (the default) against every level
unrolled, and against every mission its own chain, one scanned step (`NetworkConfig.mission_gru="scan"`): compile
and run time of its value and gradient over the whole mission table, side by side.

    python benchmarks/gru_scan.py                      # GRU widths 8 (the tests') and 128 (the paper's)
    XLA_FLAGS=--xla_backend_optimization_level=0 python benchmarks/gru_scan.py --json gru.json   # as the tests compile

Each round compiles both variants afresh, alternating, and times `--calls` calls of each; the table gives
medians over `--rounds` and the ratio to the unrolled recurrence (docs/PERFORMANCE.md, "Network kernels").
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/gru_scan.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxgrid  # noqa: E402
from train.mission_gru import MIN_SCANNED_RUN, forest_gru_recurrence, prefix_forest  # noqa: E402

UNROLLED = 10**6  # a run length no forest has: every level unrolled


def _compiled(forest, min_scanned_run: int, args):
    f = forest_gru_recurrence(forest, min_scanned_run)
    w_out = args[-1]
    loss = lambda w_h, b_h, proj: (jnp.tanh(f(w_h, b_h, proj)) * w_out).sum()  # noqa: E731
    t0 = time.perf_counter()
    compiled = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2))).lower(*args[:3]).compile()
    return compiled, time.perf_counter() - t0


def _args(forest, width: int):
    k = jax.random.split(jax.random.key(0), 4)
    return (
        jax.random.normal(k[0], (width, 3 * width)) / width**0.5,
        jax.random.normal(k[1], (3 * width,)) * 0.1,
        jax.random.normal(k[2], (1, forest.offsets[-1], 3 * width)),
        jax.random.normal(k[3], (1, forest.leaf.shape[1], width)),
    )


def measure(width: int, rounds: int, calls: int) -> list[dict]:
    forest = prefix_forest(jaxgrid.MISSION_TOKENS)
    chains = prefix_forest(jaxgrid.MISSION_TOKENS, shared=False)
    variants = {"scanned": (forest, MIN_SCANNED_RUN), "unrolled": (forest, UNROLLED),
                "chains": (chains, MIN_SCANNED_RUN)}
    compile_s = {v: [] for v in variants}
    call_s = {v: [] for v in variants}
    for _ in range(rounds):
        for name, (f, run) in variants.items():
            jax.clear_caches()
            args = _args(f, width)
            compiled, seconds = _compiled(f, run, args)
            compile_s[name].append(seconds)
            jax.block_until_ready(compiled(*args[:3]))
            t0 = time.perf_counter()
            for _ in range(calls):
                out = compiled(*args[:3])
            jax.block_until_ready(out)
            call_s[name].append((time.perf_counter() - t0) / calls)
    base_compile, base_call = statistics.median(compile_s["unrolled"]), statistics.median(call_s["unrolled"])
    return [
        dict(gru_features=width, recurrence=name, compile_s=statistics.median(compile_s[name]),
             call_ms=1e3 * statistics.median(call_s[name]),
             compile_x_unrolled=statistics.median(compile_s[name]) / base_compile,
             call_x_unrolled=statistics.median(call_s[name]) / base_call)
        for name in variants
    ]  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--widths", default="8,128", help="GRU widths, comma-separated (default: 8,128)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating compile rounds per variant (default: 3)")
    ap.add_argument("--calls", type=int, default=50, help="timed calls per round (default: 50)")
    ap.add_argument("--json", metavar="PATH", help="also write the records as JSON")
    args = ap.parse_args(argv)
    try:
        widths = [int(w) for w in args.widths.split(",")]
    except ValueError:
        print(f"error: --widths takes integers like 8,128, got {args.widths!r}", file=sys.stderr)
        return 2
    rows = [r for w in widths for r in measure(w, args.rounds, args.calls)]
    print(f"mission GRU value and gradient over the {jaxgrid.NUM_MISSIONS} missions (scanned, unrolled: their prefix "
          f"forest; chains: each its own sequence); medians of {args.rounds} rounds")  # fmt: skip
    print(f"{'width':>5} {'recurrence':<10} {'compile s':>9} {'x unrolled':>10} {'call ms':>8} {'x unrolled':>10}")
    for r in rows:
        print(f"{r['gru_features']:>5} {r['recurrence']:<10} {r['compile_s']:>9.2f} {r['compile_x_unrolled']:>10.2f} "
              f"{r['call_ms']:>8.2f} {r['call_x_unrolled']:>10.2f}")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
        print(f"wrote {len(rows)} records to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
