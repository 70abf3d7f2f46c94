"""Planner + executor vs end-to-end PPO on complex missions: the paper's Tables 10 and 11, with failure attribution.

    python benchmarks/hierarchical.py --episodes 50                     # the default rows, a few minutes
    python benchmarks/hierarchical.py                                   # 1000 episodes (the issue's size)
    python benchmarks/hierarchical.py --planner symbolic --executor oracle,all=runs/all --episodes 100
    python benchmarks/hierarchical.py --planner free,grammar,verified --model Qwen3-4B-Q4_K_M.gguf --json out.json

Every row plays the same fixed-seed complex episodes (2-4 rooms, doors locked with p=0.5, keys
boxed with p=0.5: `jaxgrid.params_for_task("complex")`, keys from `train/evaluate.py`'s eval
seed; episode i is the same whatever --episodes is). A row is a planner x an executor under the
hierarchical loop of `train/hierarchy.py` (plan once per episode, `done` switches subtask,
replan on the current scene when the plan runs out, 121 steps for everything), or an executor
trained on the complex mission itself (its checkpoint's task: `complex`, `complex_unpooled_f16`)
alone on the mission, end to end (the paper's "No Language Model").

Planners: `free`, `grammar`, `verified` (the embedded SmolLM2 GGUF with its committed LoRA adapter
through planner/llama.py, under a grammar that only spells, `--grammar-steps present`; `--adapter none`
for the base model, `--model PATH` adds the same modes for a user GGUF), `symbolic` (the exact
shortest plan). The attribution table counts each LLM row's first plans that were valid with no
repair or fallback, and of those the ones as short as the symbolic plan (`first_try_*` in --json).
Executors: `all`, `distilled`, `moe`, `plan_tuned`, `complex` (checkpoints; `NAME=PATH` overrides
the default checkpoints/NAME, or adds a row named NAME; a missing checkpoint skips its rows with a note), `oracle` (the BFS
expert of train/oracle.py on the true state: a perfect executor), `explorer` and `explorer-all` (its
search on the cells of the last 4 views or of every view, train/explorer.py). `moe` is the original's
mixture of experts (train/moe.py: a mission gate over four frozen experts). `plan_tuned` is ours, beyond
the paper: the distilled executor fine-tuned with PPO on the subtask hand-overs of complex
missions (train/plan_states.py); `plan_tuned_f16` is it with a 16-frame stack (a longer memory,
`NetworkConfig.frames`), `generalist_f8` and `generalist_f16` the distilled one with 8 and 16 frames fine-tuned
on subtask worlds and hand-overs alike, `unpooled_f16` a network without the first layer's pool
(`NetworkConfig.pool`), 16 frames, from oracle imitation and the same fine-tuning, `unpooled_f16_pickup2x` it after
8M more steps with pickup worlds drawn twice as often, `unpooled_f16_core128` that with a recurrent core
(`NetworkConfig.core`, its memory carried over the hand-overs) and 6M more steps, `unpooled_f16_core128_target` that
with a target channel (`NetworkConfig.target_channel`) and 13.9M more steps, the last 7.9M from hand-overs that keep
the frames before them (`--start-history`). The default rows are the paper's
table and its ceilings, plus ours: {verified, symbolic} x {all, distilled, moe, plan_tuned, plan_tuned_f16,
generalist_f8, generalist_f16, unpooled_f16, unpooled_f16_pickup2x, unpooled_f16_core128, unpooled_f16_core128_target,
oracle}, and complex and complex_unpooled_f16
end to end (`complex_unpooled_f16` is unpooled_f16's recipe with complex missions in place of subtasks: the fair
baseline).

Output: Table 10 (mean reward x 100 and success rate with 95% intervals, the paper's numbers
beside), Table 11 (the first 10 episodes), failure attribution per row (invalid plan,
valid-but-wrong plan, executor failure on subtask k by type, timeout), plan paths and timings.
--json PATH: one record per row. --out DIR (default out/hierarchical): episodes.csv and
episodes.json (every episode: seed, plans, subtask outcomes, reward, attribution) and GIFs
(per row: one success and one failure of each kind, the current subtask on every frame).

Plans of the first round depend only on the scene, so each planner plans each episode once and
its rows share the plans; LLM plans are also cached on disk by scene (planner/cache.py;
--no-cache to decode every plan). plan_s counts the planner's own time for the plans a row
used (each distinct scene once, as with a cache); plan_wall_s the time spent calling it in this run; exec_s the jitted executor loop
(compilation apart, compile_s).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

if __package__ in (None, ""):  # `python benchmarks/hierarchical.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxgrid  # noqa: E402
from benchmarks.hierarchical_output import format_attribution, format_table_10, format_table_11, write_outputs  # noqa: E402
from benchmarks.records import write_json  # noqa: E402
from planner.symbolic import SymbolicPlanner  # noqa: E402
from planner.verify import verify  # noqa: E402
from train.evaluate import EVAL_SEED, eval_keys, eval_layouts, summarize  # noqa: E402
from train.episode_log import ATTRIBUTIONS, EXECUTOR, TIMEOUT_FAIL  # noqa: E402
from train.executors import EXPERTS, make_executor  # noqa: E402
from train.executors import Executor  # noqa: E402
from train.hierarchy import LoopConfig, run_hierarchical  # noqa: E402

PLANNERS = ("free", "grammar", "verified", "symbolic")
LLM_MODES = ("free", "grammar", "verified")
CHECKPOINTS = ("all", "distilled", "moe", "plan_tuned", "plan_tuned_f16", "generalist_f8", "generalist_f16", "unpooled_f16",
               "unpooled_f16_pickup2x", "unpooled_f16_core128", "unpooled_f16_core128_target", "complex",
               "complex_unpooled_f16")
EXECUTORS = (*CHECKPOINTS, *EXPERTS)
CHECKPOINT_DEFAULTS = {name: f"checkpoints/{name}" for name in CHECKPOINTS}
DEFAULT_PLANNERS = "verified,symbolic"
DEFAULT_EXECUTORS = ",".join((*CHECKPOINTS, "oracle"))  # every committed executor, then the ceiling
TASK = "complex"

# SPEC Part B 8: Table 10 (mean reward x 100; likely 10-episode means); Table 11 is in hierarchical_output.py.
# The MoE is not in the paper's tables: 57 is the original's README (SPEC Part B 5.4).
PAPER_TABLE_10 = {"all": ("PPO", 33), "distilled": ("Distilled PPO", 55), "moe": ("MoE (README)", 57), "complex": ("No LM", 43)}


class UsageError(Exception):
    pass


# --- configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class PlannerSpec:
    mode: str  # free | grammar | verified | symbolic
    model: str | None = None  # GGUF path (None = the embedded model)

    @property
    def label(self) -> str:
        if self.mode == "symbolic":
            return "symbolic"
        name = "smollm2" if self.model is None else Path(self.model).stem
        return f"{name} {self.mode}"


@dataclass(frozen=True)
class BenchConfig:
    """The run's settings, parsed once from the command line."""

    episodes: int
    seed: int = EVAL_SEED
    max_replans: int = 2
    reset_stack: bool = False
    decoder: str = "choices"
    grammar_steps: str = "present"
    repairs: int = 2
    threads: int = 1
    cache_dir: str | None = None
    no_cache: bool = False
    no_gif: bool = False
    adapter: str = "default"  # the committed LoRA adapter with the embedded model; "none" for the base model

    def __post_init__(self):
        if self.episodes <= 0:
            raise UsageError("--episodes must be positive")
        if self.max_replans < 0 or self.repairs < 0 or self.threads < 1:
            raise UsageError("--max-replans and --repairs must be >= 0, --threads >= 1")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BenchConfig:
        return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


@dataclass
class Row:
    planner: PlannerSpec | None  # None: end-to-end
    executor: str
    label: str
    record: dict = field(default_factory=dict)
    logs: list = field(default_factory=list)


def parse_executors(text: str) -> dict[str, str | None]:
    """'all,distilled=PATH,oracle,mine=PATH' -> {name: checkpoint path (None for the experts)}; a name of
    EXECUTORS without a path is its default checkpoint, any other name needs one (a new row)."""
    out = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, path = item.partition("=")
        if name not in EXECUTORS and not (name and path):
            raise UsageError(f"unknown executor {name!r}; choose from {', '.join(EXECUTORS)} or name a checkpoint "
                             "(NAME=PATH)")
        if name in EXPERTS and path:
            raise UsageError(f"the {name} executor takes no checkpoint")
        out[name] = None if name in EXPERTS else (path or CHECKPOINT_DEFAULTS[name])
    if not out:
        raise UsageError("--executor names no executor")
    return out


def parse_planners(text: str, models: list[str]) -> list[PlannerSpec]:
    modes = [part.strip() for part in text.split(",") if part.strip()]
    bad = [m for m in modes if m not in PLANNERS]
    if bad:
        raise UsageError(f"unknown planner {bad[0]!r}; choose from {', '.join(PLANNERS)}")
    specs = [PlannerSpec(m) for m in dict.fromkeys(modes)]
    llm = [m for m in dict.fromkeys(modes) if m in LLM_MODES] or ["verified"]
    for model in models:
        specs += [PlannerSpec(m, model) for m in llm]
    return specs


def row_label(planner: PlannerSpec | None, executor: str) -> str:
    if planner is None:
        return f"{executor} end-to-end"
    return f"{planner.label} + {executor}"


# --- building planners and executors -----------------------------------------------------


def make_planners(specs: list[PlannerSpec], cfg: BenchConfig) -> dict[PlannerSpec, object]:
    """Each spec's planner, or the reason it cannot run (a string). One loaded model per GGUF file."""
    out, loaded = {}, {}
    for spec in specs:
        if spec.mode == "symbolic":
            out[spec] = SymbolicPlanner()
            continue
        if spec.model not in loaded:
            try:
                loaded[spec.model] = load_llm(spec.model, cfg)
            except Exception as err:  # a model that cannot load skips its rows; the others still run
                loaded[spec.model] = f"{type(err).__name__}: {err}"
        base = loaded[spec.model]
        if isinstance(base, str):
            out[spec] = base
            continue
        from planner.decoding import DecodeConfig

        steps = "none" if spec.mode == "free" else cfg.grammar_steps
        out[spec] = base.with_decode(DecodeConfig(mode=spec.mode, grammar_steps=steps, repairs=cfg.repairs))
    return out


def load_llm(model: str | None, cfg: BenchConfig):
    from planner.cache import PlanCache
    from planner.llama import LlamaConfig, LlamaCppPlanner

    cache = None if cfg.no_cache else PlanCache(cfg.cache_dir)
    config = LlamaConfig(model=model, n_threads=cfg.threads, decoder=cfg.decoder, adapter=cfg.adapter)
    planner = LlamaCppPlanner(config, cache=cache)
    planner.warm_up()
    print(f"# planner model {planner.model_label}: load {planner.load_s:.2f} s, warm-up {planner.warm_s:.2f} s, "
          f"decoder {cfg.decoder}, {cfg.threads} thread(s)", flush=True)  # fmt: skip
    return planner


# --- one row -------------------------------------------------------------------------------


def paper_comparable(row: Row) -> bool:
    """The paper's rows are an LLM planner + the all / distilled executor (and the original
    README's MoE), and the end-to-end model."""
    if row.planner is None:
        return row.executor == "complex"
    return row.planner.mode in LLM_MODES and row.executor in ("all", "distilled", "moe")


def first_try_counts(first_plans: list, planner: PlannerSpec | None) -> dict:
    """How many of the episodes' first plans the LLM got right by itself: valid on the true scene with no repair and
    no fallback, and of those, as short as the symbolic planner's plan for the same scene text. None for the symbolic
    planner and end-to-end rows."""
    if planner is None or planner.mode == "symbolic":
        return dict(first_try_valid=None, first_try_shortest=None, first_try_shortest_rate=None)
    symbolic = SymbolicPlanner()
    first = [p for p in first_plans if p.path == "llm_first_try" and p.valid_true]
    n_shortest = sum(len(p.steps) == len(symbolic.plan(p.scene_text).steps or ()) for p in first)
    return dict(first_try_valid=len(first), first_try_shortest=n_shortest,
                first_try_shortest_rate=n_shortest / len(first_plans) if first_plans else None)


def row_record(row: Row, logs, timing, meta: dict, cfg: BenchConfig) -> dict:
    rewards = np.array([log.reward for log in logs], np.float64)
    lengths = np.array([log.steps for log in logs])
    summary = summarize(dict(reward=rewards, length=lengths, mission_id=np.full(len(logs), jaxgrid.mission_id("go to goal"))))[0]
    failures = collections.Counter(log.attribution for log in logs if log.attribution)
    by_kind = {cat: collections.Counter(log.failed_kind for log in logs if log.attribution == cat) for cat in (EXECUTOR, TIMEOUT_FAIL)}
    by_subtask = collections.Counter(f"{log.failed_subtask}:{log.failed_kind}" for log in logs if log.attribution == EXECUTOR)
    first_plans = [log.plans[0] for log in logs if log.plans]
    all_plans = [plan for log in logs for plan in log.plans]
    distinct = {}  # what planning would cost this row alone, with plans cached by scene: each scene once
    for plan in all_plans:
        distinct.setdefault(plan.scene_text, plan.latency_s)
    paper = PAPER_TABLE_10.get(row.executor) if paper_comparable(row) else None
    record = dict(
        row=row.label,
        planner=row.planner.label if row.planner else None,
        planner_mode=row.planner.mode if row.planner else None,
        planner_model=(row.planner.model or "embedded") if row.planner and row.planner.mode != "symbolic" else None,
        decoder=cfg.decoder if row.planner and row.planner.mode != "symbolic" else None,
        grammar_steps=cfg.grammar_steps if row.planner and row.planner.mode in ("grammar", "verified") else None,
        executor=row.executor,
        **meta,
        episodes=len(logs),
        eval_seed=cfg.seed,
        max_replans=cfg.max_replans if row.planner else 0,
        reset_stack=bool(cfg.reset_stack),
        mean_reward_x100=summary["reward_x100"],
        mean_reward_x100_ci95=summary["reward_ci"],
        success_rate=summary["success_pct"] / 100,
        success_rate_ci95=[v / 100 for v in summary["success_ci"]],
        mean_steps=summary["mean_length"],
        paper_name=paper[0] if paper else None,
        paper_mean_reward_x100=paper[1] if paper else None,
        failed=int(sum(failures.values())),
        failures={cat: failures.get(cat, 0) for cat in ATTRIBUTIONS},
        executor_failures_by_kind=dict(sorted(by_kind[EXECUTOR].items())),
        timeouts_by_kind=dict(sorted(by_kind[TIMEOUT_FAIL].items())),
        executor_failures_by_subtask=dict(sorted(by_subtask.items())),
        first_plan_paths=dict(sorted(collections.Counter(p.path for p in first_plans).items())),
        first_plans_valid=sum(p.valid for p in first_plans),
        first_plans_valid_true=sum(p.valid_true for p in first_plans),
        **first_try_counts(first_plans, row.planner),
        planner_calls=len(all_plans),
        replans=len(all_plans) - len(first_plans),
        plan_s=float(sum(distinct.values())),
        plan_latency_mean_s=float(np.mean(list(distinct.values()))) if distinct else None,
        distinct_plans=len(distinct),
        plan_wall_s=timing.plan_wall_s,
        plans_from_cache=sum(p.cached for p in all_plans),
        exec_s=timing.exec_s,
        compile_s=timing.compile_s,
        segments=timing.segments,
        first10_rewards=[float(r) for r in rewards[:10]],
    )
    return record


def run_row(row: Row, executor: Executor, meta: dict, planner, layouts, memo: dict | None, cfg: BenchConfig) -> dict:
    env_params = jaxgrid.params_for_task(TASK)
    config = LoopConfig(max_replans=cfg.max_replans, reset_stack=cfg.reset_stack)
    key = jax.random.key(cfg.seed)
    logs, timing = run_hierarchical(executor, planner, verify, env_params, layouts, key, config, memo=memo)
    row.logs = logs
    row.record = row_record(row, logs, timing, meta, cfg)
    adapter = getattr(planner, "adapter_path", None)  # the LoRA adapter the LLM planner loaded (None: the base model)
    row.record["planner_adapter"] = adapter.name if adapter is not None else None
    return row.record


# --- main ----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="benchmarks/hierarchical.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])  # fmt: skip
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--planner", default=DEFAULT_PLANNERS, help=f"comma list of {', '.join(PLANNERS)} (default {DEFAULT_PLANNERS})")
    p.add_argument("--executor", default=DEFAULT_EXECUTORS,
                   help=f"comma list of {', '.join(EXECUTORS)}, NAME=PATH for a checkpoint (a known NAME's "
                        f"or a new row's; default {DEFAULT_EXECUTORS})")
    p.add_argument("--model", action="append", default=[], metavar="PATH",
                   help="a user GGUF file or hf:OWNER/REPO/FILE.gguf: adds its rows for the LLM modes in --planner (verified if none); repeatable")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="eval seed (default: train/evaluate.py's)")
    p.add_argument("--out", type=Path, default=Path("out/hierarchical"), help="per-episode CSV/JSON and GIFs")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="one record per table row")
    p.add_argument("--max-replans", type=int, default=2, help="planner calls after the first per episode (default 2)")
    p.add_argument("--reset-stack", action="store_true", help="zero the executor's frame stack at every new subtask")
    p.add_argument("--decoder", default="choices", choices=("choices", "gbnf"),
                   help="constrained decoder: token-trie choices (default, fast) or llama.cpp's GBNF sampler")
    p.add_argument("--grammar-steps", default="present", choices=("present", "useful", "valid"),
                   help="what the grammar allows before the mission (grammar and verified modes): present (default: "
                        "it only spells, any step naming an object in the scene), useful, or valid (the world's rules)")
    p.add_argument("--repairs", type=int, default=2, help="back-prompts after an invalid plan (verified mode)")
    p.add_argument("--threads", type=int, default=1, help="llama.cpp threads")
    p.add_argument("--cache-dir", default=None, help="plan cache directory (default ~/.cache/jaxgrid-planner/plans)")
    p.add_argument("--no-cache", action="store_true", help="decode every LLM plan (no disk cache)")
    p.add_argument("--no-gif", action="store_true", help="skip the GIFs")
    p.add_argument("--adapter", default="default", metavar="PATH|default|none",
                   help="LoRA adapter for the embedded model: default (the committed planner/data/adapters one), "
                        "none (the base model) or a GGUF path")
    return p


def end_to_end(meta: dict | str) -> bool:
    """An executor trained on the complex mission itself (`trained_task` in its metadata) plays it without a planner."""
    return isinstance(meta, dict) and meta.get("trained_task") == TASK


def plan_rows(planners: list[PlannerSpec], loaded: dict) -> list[Row]:
    """Each executor under every planner, or alone on the mission when it was trained end to end; an executor that did
    not load keeps its rows (skipped with its reason), end to end when its name is `complex`."""
    rows = []
    for name, (executor, meta) in loaded.items():
        if end_to_end(meta) or (executor is None and name == TASK):
            rows.append(Row(None, name, row_label(None, name)))
            continue
        rows += [Row(spec, name, row_label(spec, name)) for spec in planners]
    return rows


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = BenchConfig.from_args(args)
        executors = parse_executors(args.executor)
        specs = parse_planners(args.planner, args.model)
    except UsageError as err:
        print(f"benchmarks/hierarchical.py: error: {err}", file=sys.stderr)
        return 2
    print(f"# hierarchical benchmark on {platform.node()} ({os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}), "
          f"jax {jax.__version__} {jax.default_backend()}; {cfg.episodes} episodes, eval seed {cfg.seed}", flush=True)  # fmt: skip

    loaded = {name: make_executor(name, path) for name, path in executors.items()}
    for name, (executor, meta) in loaded.items():
        if executor is None:
            print(f"# executor {name}: {meta}", flush=True)
    rows = plan_rows(specs, loaded)
    needed = {row.planner for row in rows if row.planner is not None and loaded[row.executor][0] is not None}
    planners = make_planners([s for s in specs if s in needed], cfg)
    for spec, planner in planners.items():
        if isinstance(planner, str):
            print(f"# planner {spec.label}: skipped: {planner}", flush=True)

    env_params = jaxgrid.params_for_task(TASK)
    layouts = eval_layouts(env_params, eval_keys(TASK, cfg.episodes, cfg.seed))
    memos = {spec: {} for spec in specs}
    records, done_rows = [], []
    for row in rows:
        executor, meta = loaded[row.executor]
        planner = planners.get(row.planner) if row.planner else None
        reason = meta if executor is None else (f"skipped: planner unavailable: {planner}" if isinstance(planner, str) else None)
        if reason:
            records.append(dict(row=row.label, planner=row.planner.label if row.planner else None, executor=row.executor,
                                skipped=True, reason=reason))  # fmt: skip
            continue
        start = time.perf_counter()
        record = run_row(row, executor, meta, planner, layouts, memos.get(row.planner), cfg)
        records.append(record)
        done_rows.append(row)
        print(f"# {row.label}: reward x100 {record['mean_reward_x100']:.1f}, success {record['success_rate'] * 100:.1f}% "
              f"({time.perf_counter() - start:.1f} s: plan {record['plan_wall_s']:.1f}, exec {record['exec_s']:.1f}, "
              f"compile {record['compile_s']:.1f})", flush=True)  # fmt: skip

    print()
    print(format_table_10(records, cfg.episodes, cfg.seed))
    print()
    print(format_table_11(records))
    print()
    print(format_attribution(records))
    if done_rows:
        written = write_outputs(args.out, done_rows, layouts, env_params, cfg.seed, gifs=not cfg.no_gif)
        gifs = sum(p.suffix == ".gif" for p in written)
        print(f"\n# wrote {args.out}/episodes.csv, episodes.json and {gifs} GIFs under {args.out}/gifs")
    if args.json:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
