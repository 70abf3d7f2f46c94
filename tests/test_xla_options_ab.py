"""benchmarks/xla_options_ab.py: options parse as XLA takes them, each side is compiled with its own options (a
wrong option name is a clear error), and the records carry the two sides' output difference (the timing itself is a
script; the programs here are stand-ins that compile in a moment)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from benchmarks import xla_options_ab as ab

OPTION = "xla_cpu_use_fusion_emitters"


def _known(option: str) -> bool:
    try:
        jax.jit(lambda x: x + 1).lower(1.0).compile(compiler_options={option: False})
        return True
    except jax.errors.JaxRuntimeError:
        return False


needs_option = pytest.mark.skipif(not _known(OPTION), reason=f"this jaxlib has no {OPTION} (checked on 0.10)")


def test_options_parse_to_the_types_xla_takes():
    parsed = ab.parse_options(["a=false", "b=TRUE", "c=3", "d=0.5", "e=fast"])
    assert parsed == dict(a=False, b=True, c=3, d=0.5, e="fast")
    with pytest.raises(ValueError, match="NAME=VALUE"):
        ab.parse_options(["xla_cpu_use_fusion_emitters"])


def test_the_difference_is_the_largest_over_numeric_leaves():
    a = dict(x=jnp.array([1.0, 2.0]), n=jnp.array([3]), key=jax.random.key(0))
    b = dict(x=jnp.array([1.0, 2.5]), n=jnp.array([1]), key=jax.random.key(0))
    assert ab.max_difference(a, a) == 0.0
    assert ab.max_difference(a, b) == 2.0
    assert ab.max_difference(a, dict(a, key=jax.random.key(1))) > 0  # keys are outputs too


def _toy_factory():
    return ab._fresh(lambda m: jnp.tanh(m @ m.T).sum(0), jnp.linspace(0.0, 1.0, 64).reshape(8, 8))


@needs_option
def test_each_side_is_compiled_with_its_own_options_and_the_records_pair_up():
    seen = []

    class Lowered:  # records what each compile was given, then compiles for real
        def __init__(self, lowered):
            self.lowered = lowered

        def compile(self, compiler_options):
            seen.append(dict(compiler_options))
            return self.lowered.compile(compiler_options=compiler_options)

    toy = _toy_factory()

    def make():  # a new lowering for every compile, so no cache answers one side with the other's program
        lowered, args = toy()
        made.append(lowered)
        return Lowered(lowered), args

    made = []
    records = ab.compare({"toy": make}, {"xla_cpu_use_fusion_emitters": False}, level=0, rounds=2, calls=2)
    assert len(made) == 4 and len({id(m) for m in made}) == 4
    base, opt = {"xla_backend_optimization_level": 0}, {"xla_backend_optimization_level": 0,
                                                        "xla_cpu_use_fusion_emitters": False}  # fmt: skip
    assert seen == [base, opt, base, opt]  # alternating rounds, the level on both sides
    assert [(r["program"], r["side"]) for r in records] == [("toy", "defaults"), ("toy", "options")]
    assert records[0]["x_defaults_compile"] == 1.0 and records[0]["x_defaults_call"] == 1.0
    assert records[1]["x_defaults_call"] == pytest.approx(records[1]["call_s"] / records[0]["call_s"])
    assert records[1]["max_abs_difference"] < 1e-5  # the same function under either emitter


def test_an_unknown_option_is_a_one_line_usage_error(capsys):
    assert ab.main(["--options", "xla_cpu_no_such_option=1", "--programs", "generator", "--layouts", "2",
                    "--rounds", "1", "--calls", "1", "--task", "goto_goal"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "xla_cpu_no_such_option" in err and "\n" not in err
    assert ab.main(["--options", "a=1", "--programs", "nothing"]) == 2


@needs_option
def test_the_cli_prints_its_table_and_writes_one_record_per_row(tmp_path, capsys):
    out = tmp_path / "ab.json"
    assert ab.main(["--options", "xla_cpu_use_fusion_emitters=false", "--programs", "generator", "--task", "goto_goal",
                    "--layouts", "2", "--rounds", "1", "--calls", "1", "--level", "0", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    records = json.loads(out.read_text())
    assert [r["side"] for r in records] == ["defaults", "options"] and records[0]["program"] == "generator x2"
    assert records[1]["options"] == {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
    assert records[0]["max_abs_difference"] == 0.0  # the generator draws integers: the same layouts either way
    assert "generator x2" in printed and f"# wrote 2 records to {out}" in printed
