"""benchmarks/planner.py: its main path offline, the table, the --json records and argument errors.

The LLM rows run a scripted stand-in for the llama.cpp planner: a `LlamaCppPlanner` subclass
that loads no model and answers each paper scene with a result the test chose (valid, invalid,
unparsable, repaired, fallback), with known latencies and token counts, so that every count in
a row is known in advance. It inherits the real `with_decode`, so the benchmark's per-row
decoding settings reach it as they reach the real planner. tests/test_planner_llama.py covers
the real backend with the embedded model.
"""

from __future__ import annotations

import collections
import json
import re
from pathlib import Path

import pytest

from benchmarks import planner as bench
from planner.base import PlanResult
from planner.llama import LlamaConfig, LlamaCppPlanner
from planner.symbolic import shortest_plan
from planner.verify import verify

PAPER = {case.id: case for case in bench.paper_cases()}
IDS = list(PAPER)  # file order: gtg_0, gtg_1, ..., multi_6

# What the scripted planner answers per paper scene; every other scene gets its reference plan first try.
SCRIPT = {
    "gtg_0": dict(steps=None, path="failed", failures=("parse_error", "parse_error")),
    "gtg_1": dict(steps=("go to goal", "go to goal"), path="llm_first_try"),  # invalid: step_after_goal
    "multi_0": dict(path="repaired", failures=("not_shortest",)),  # valid at first, but longer
    "multi_2": dict(path="repaired", failures=("unreachable",)),
    "multi_4": dict(path="fallback", failures=("parse_error", "not_shortest")),
}
MULTI_STEP = ("multi_2", "multi_4", "multi_6")  # the scenes whose reference has more than one step


def scripted_result(case_id: str) -> PlanResult:
    i = IDS.index(case_id)
    script = dict(steps=PAPER[case_id].reference, path="llm_first_try", failures=()) | SCRIPT.get(case_id, {})
    return PlanResult(
        raw_text="", latency_s=0.1 * (i + 1), tokens_generated=i + 1, attempts=1 + len(script["failures"]),
        llm_decisions=2 if case_id in MULTI_STEP else 0, **script,
    )  # fmt: skip


# The counts a row of the scripted planner on the paper scenes must show (15 scenes).
EXPECTED = dict(
    n_scenes=15, exact=13, exact_of_14_scored=12, valid=13, valid_and_shortest=13, invalid=2,
    invalid_reasons={"parse_error": 1, "step_after_goal": 1},
    paths={"failed": 1, "fallback": 1, "llm_first_try": 11, "repaired": 2},
    first_try_valid=11,  # 10 valid first tries, and multi_0 (valid, rejected only as not shortest)
    first_try_valid_and_shortest=10, multi_step_scenes=3, multi_step_valid_and_shortest=3,
    plans_with_llm_decisions=3, tokens_generated_total=120, tokens_generated_mean=8,
)  # fmt: skip


class ScriptedLlama(LlamaCppPlanner):
    """The llama.cpp planner's interface without a model. `calls` (shared by its `with_decode`
    copies) records every plan with the decoding settings it ran under, and the warm-state calls."""

    calls: list = []

    def __init__(self, config: LlamaConfig | None = None, cache=None, verbose=False):
        config = LlamaConfig() if config is None else config
        self.config, self.cache = config, cache
        self.model_path = Path("scripted-7b.gguf")
        self.adapter_path = None if config.adapter in (None, "none", "default") else Path(config.adapter)
        self.name = f"llama.cpp:{self.model_path.name}:{config.decode.mode}"
        self.load_s = 0.25
        self._prefix = None

    def warm_up(self):
        if self._prefix is None:
            self._prefix = [1] * 9
            self.calls.append("warm_up")

    def forget_warm_state(self):
        self._prefix = None
        self.calls.append("forget")

    def plan(self, text: str) -> PlanResult:
        case_id = next(c.id for c in PAPER.values() if c.text == text)
        self.calls.append((self.config.decode.mode, self.config.decode.grammar_steps, self.config.decoder, case_id))
        return scripted_result(case_id)


@pytest.fixture
def scripted_llama(monkeypatch):
    monkeypatch.setattr("planner.llama.LlamaCppPlanner", ScriptedLlama)
    monkeypatch.setattr(ScriptedLlama, "calls", [])
    return ScriptedLlama.calls


def table_lines(out: str) -> tuple[str, list[str]]:
    """The header and the row lines of the benchmark's table (up to the blank line before Table 6)."""
    lines = out.splitlines()
    start = lines.index(bench.HEADER)
    end = lines.index("", start)
    return lines[start], [line for line in lines[start + 1 : end] if not line.startswith("#")]


LEFT = ("model", "mode", "grammar", "decoder", "scenes")  # left-aligned columns; the rest are right-aligned
RIGHT = ("exact", "fallbk", "med_s", "p90_s", "cold_s", "tokens", "decided")  # right-aligned with no trailing pad


def assert_aligned(header: str, row: str):
    """Every value sits in its header's column: left-aligned ones start where the name starts,
    right-aligned ones end where it ends, and the free-text tail starts after the fixed columns."""
    for name in LEFT:
        start = re.search(rf"\b{name}\b", header).start()
        assert row[start] != " " and (start == 0 or row[start - 1] == " "), (name, header, row)
    for name in RIGHT:  # a missing value is a dash near the column's end ("  - ")
        end = re.search(rf"\b{name}\b", header).end()
        assert row[end] == " " and (row[end - 1] != " " or row[end - 3 : end].strip() == "-"), (name, header, row)
    fixed = header.index("  paths")
    assert row[fixed - 1] != " " and row[fixed : fixed + 2] == "  " and row[fixed + 2] != " ", (header, row)


# --- the main path -------------------------------------------------------------------


def test_adapter_rows_run_beside_the_base_rows(tmp_path, capsys, scripted_llama):
    out_json = tmp_path / "rows.json"
    args = ["--generated", "0", "--rows", "grammar:present:choices", "--cold", "0", "--json", str(out_json)]
    assert bench.main(args + ["--adapter", "none", "tuned.gguf"]) == 0
    out = capsys.readouterr().out
    header, lines = table_lines(out)
    assert [line.split()[:3] for line in lines] == [["symbolic", "symbolic", "-"], ["scripted-7b.", "grammar", "present"],
                                                     ["scripte+lora", "grammar", "present"]]  # fmt: skip
    for line in lines:
        assert_aligned(header, line)
    assert "# scripted-7b.gguf+tuned.gguf: load" in out
    assert [r.get("adapter") for r in json.loads(out_json.read_text())[4:]] == [None, None, "tuned.gguf"]



def test_symbolic_and_llm_rows_table_and_json(tmp_path, capsys, scripted_llama):
    out_json = tmp_path / "rows.json"
    rows_arg = ["grammar:valid:gbnf", "verified:useful:choices", "free:none:-"]
    assert bench.main(["--generated", "0", "--rows", *rows_arg, "--cold", "2", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    header, lines = table_lines(out)
    assert len(lines) == 4  # symbolic, then one LLM row per --rows entry (paper scenes only)
    for line in lines:
        assert_aligned(header, line)
    cells = [line.split() for line in lines]
    assert cells[0][:10] == ["symbolic", "symbolic", "-", "-", "paper", "15/15", "15/15", "15/15", "3/3", "0.0%"]
    assert cells[0][12:] == ["-", "0.0", "-", "symbolic=15", "invalid:", "-"]  # no cold runs, tokens, LLM decisions
    for cell, spec in zip(cells[1:], rows_arg, strict=True):
        mode, steps, decoder = spec.split(":")
        cold = cell[12]
        assert cell[:12] == ["scripted-7b.", mode, steps, decoder, "paper", "13/15", "13/15", "13/15", "3/3", "6.7%",
                             "0.80", "1.36"]  # fmt: skip
        assert cold != "-" and float(cold) >= 0
        assert cell[13:] == ["8.0", "3", "failed=1", "fallback=1", "llm_first_try=11", "repaired=2", "invalid:",
                             "parse_error:1,step_after_goal:1"]  # fmt: skip
    assert "# scripted-7b.gguf: load 0.25 s, system prompt 9 tokens warmed in" in out
    # Table 6: the paper's four rows, then ours (the 14 scored scenes)
    table6 = out[out.index("Table 6") :].splitlines()[1:]
    assert [line.split()[0] for line in table6[:4]] == [m for m, _ in bench.PAPER_TABLE_6]
    assert "14/14   (ours; 15/15 all, 15/15 valid, 15/15 valid first try, fallback 0)" in table6[4]
    assert table6[5].split()[:2] == ["scripted-7b.gguf", "grammar/valid/gbnf"]
    assert "12/14   (ours; 13/15 all, 13/15 valid, 11/15 valid first try, fallback 1)" in table6[5]

    # each row planned every paper scene under its own decoding settings, then `--cold` scenes from a cold cache
    for spec in rows_arg:
        mode, steps, decoder = spec.split(":")
        decoder = LlamaConfig().decoder if decoder == "-" else decoder  # "-": the planner's default decoder
        planned = [c[3] for c in scripted_llama if isinstance(c, tuple) and c[:3] == (mode, steps, decoder)]
        assert planned == IDS + IDS[:2], spec
    assert scripted_llama.count("forget") == 2 * len(rows_arg)

    # --json: the paper's rows, then one record per table row in the same order
    records = json.loads(out_json.read_text())
    assert [r["source"] for r in records] == ["paper"] * 4 + ["ours"] * 4
    assert [(r["model"], r["exact_of_14_scored"]) for r in records[:4]] == list(bench.PAPER_TABLE_6)
    ours = records[4:]
    assert [(r["model"][:12], r["mode"], r["grammar_steps"], r["scene_set"]) for r in ours] == [
        (c[0], c[1], c[2], c[4]) for c in cells
    ]
    for r in ours:
        assert r["valid"] + r["invalid"] == r["n_scenes"] == sum(r["paths"].values())
        assert sum(r["invalid_reasons"].values()) == r["invalid"]
        # units are in the key names: durations in seconds (_s), rates as fractions (_rate)
        for key, value in r.items():
            if any(word in key for word in ("latency", "load", "wall")):
                assert key.endswith("_s"), key
            if key.endswith("_rate") and value is not None:
                assert 0.0 <= value <= 1.0, key
    for r in ours[1:]:
        assert {k: r[k] for k in EXPECTED} == EXPECTED
        assert r["latency_median_warm_s"] == pytest.approx(0.8)  # the scripted latencies: 0.1, 0.2, ..., 1.5 s
        assert r["latency_p90_warm_s"] == pytest.approx(1.36)  # 0.6 of the way from the 13th to the 14th
        # the plans with LLM decisions: multi_2, multi_4, multi_6 at 1.1, 1.3, 1.5 s
        assert r["latency_median_warm_when_llm_decided_s"] == pytest.approx(1.3)
        assert r["fallback_rate"] == pytest.approx(1 / 15) and r["valid_and_shortest_rate"] == pytest.approx(13 / 15)
        assert r["cold_samples"] == 2 and r["latency_median_cold_s"] >= 0 and r["model_load_s"] == 0.25
        assert r["backend"] == "llama.cpp" and r["threads"] == 1
    assert ours[0]["cold_samples"] == 0 and ours[0]["tokens_generated_total"] == 0
    assert f"# wrote 8 records to {out_json}" in out


def test_a_model_that_cannot_load_is_reported_and_the_rest_still_runs(tmp_path, capsys):
    missing = tmp_path / "no_such_model.gguf"
    out_json = tmp_path / "rows.json"
    assert bench.main(["--generated", "0", "--no-embedded", "--model", str(missing), "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"^# model {re.escape(str(missing))}: \w+Error: .+$", out, re.MULTILINE), out
    assert [(r["source"], r["model"]) for r in json.loads(out_json.read_text())][4:] == [("ours", "symbolic")]


@pytest.mark.slow
def test_generated_scenes_rows(capsys, scripted_llama, monkeypatch):
    cases = bench.generated_cases(3, seed=0)  # compiles jaxgrid's generator for the complex world (a few s)
    assert [c.id for c in cases] == ["gen_0_0", "gen_0_1", "gen_0_2"]
    for case in cases:
        assert case.reference == shortest_plan(case.truth) and verify(case.reference, case.truth).ok
        assert case.accepted == (case.reference,) and not case.scored_by_paper
    # main draws them the same way (generated once here: each call compiles the generator afresh)
    drawn = []
    monkeypatch.setattr(bench, "generated_cases", lambda n, seed: drawn.append((n, seed)) or cases[:n])
    # the scripted planner knows the paper scenes only: give it the generated ones' references
    refs = {c.text: c for c in cases}
    monkeypatch.setattr(ScriptedLlama, "plan", lambda self, text: PlanResult(
        steps=refs[text].reference, raw_text="", path="llm_first_try", latency_s=0.5, tokens_generated=4)
        if text in refs else scripted_result(next(c.id for c in PAPER.values() if c.text == text)))  # fmt: skip
    assert bench.main(["--generated", "3", "--free-generated", "1", "--rows", "free:none:-", "verified:valid:choices",
                       "--cold", "0"]) == 0  # fmt: skip
    assert drawn == [(3, 0)]
    out = capsys.readouterr().out
    assert "# generated scenes: 3, reference plan lengths {" in out
    header, lines = table_lines(out)
    for line in lines:
        assert_aligned(header, line)
    # under each generated row, its first-try share and the counts by reference plan length
    lengths = collections.Counter(len(c.reference) for c in cases)
    by_length = ", ".join(f"{k}: {v}/{v}/{v}" for k, v in sorted(lengths.items()))
    assert out.count(f"#   generated: first try shortest 3/3; by plan length (first try / all shortest / scenes): {by_length}") == 2
    got = [(c[1], c[4], c[5], c[6]) for c in map(str.split, lines)]
    assert got == [
        ("symbolic", "paper", "15/15", "15/15"),
        ("symbolic", "generated", "-", "3/3"),  # no exact column for generated scenes
        ("free", "paper", "13/15", "13/15"),
        ("free", "generated", "-", "1/1"),  # free mode: --free-generated scenes only
        ("verified", "paper", "13/15", "13/15"),
        ("verified", "generated", "-", "3/3"),
    ]


# --- arguments -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv,names",
    [
        (["--rows", "verified:valid"], "--rows entry 'verified:valid' is not mode:grammar_steps:decoder"),
        (["--rows", "free:none:fast"], "decoder must be gbnf, choices or -"),
        (["--rows", "grammar:valid:gbnf", "guess:none:-"], "--rows entry 'guess:none:-': mode must be one of"),
        (["--rows", "grammar:none:gbnf"], "--rows entry 'grammar:none:gbnf': grammar mode needs grammar_steps"),
        (["--rows", "verified:all:gbnf"], "grammar_steps must be one of"),
        (["--generated", "-1"], "--generated must be >= 0, got -1"),
        (["--free-generated", "-2"], "--free-generated must be >= 0, got -2"),
        (["--cold", "-1"], "--cold must be >= 0"),
        (["--repairs", "-1"], "--repairs must be >= 0"),
        (["--threads", "0"], "--threads must be at least 1, got 0"),
    ],
)
def test_argument_errors_exit_2_with_one_line_before_any_work(argv, names, capsys, scripted_llama):
    assert bench.main(["--generated", "0"] + argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and not scripted_llama  # nothing measured, no model loaded
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("benchmarks/planner.py: error: ") and names in err, err


def test_malformed_numbers_are_argparse_usage_errors(capsys):
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--generated", "many"])
    assert exit_info.value.code == 2 and "--generated: invalid int value: 'many'" in capsys.readouterr().err


def test_default_rows_are_well_formed():
    for spec in bench.DEFAULT_ROWS:
        mode, steps, decoder = bench.parse_row(spec)
        assert f"{mode}:{steps}:{decoder}" == spec


def test_percentile_interpolates_between_ranks():
    assert bench.percentile([], 0.9) is None
    assert bench.percentile([5.0], 0.9) == 5.0
    assert bench.percentile([3.0, 1.0, 2.0, 4.0], 0.5) == 2.5  # unsorted input
    assert bench.percentile(list(range(11)), 0.9) == pytest.approx(9.0)
    assert bench.percentile([0.0, 10.0], 0.25) == 2.5
