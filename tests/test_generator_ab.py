"""benchmarks/generator_ab.py: it compares the generator at a git ref with the working tree's on the same keys, and
refuses a pair that draws different layouts (the timing itself is a script; the two
versions here are stand-ins that compile in a moment)."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import types
import typing

import jax
import pytest

from benchmarks import generator_ab
from jaxgrid import generator

ROOT = pathlib.Path(__file__).resolve().parents[1]
IN_GIT = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode == 0


@pytest.mark.skipif(not IN_GIT, reason="needs a git checkout")
def test_the_baseline_is_the_refs_generator_as_a_module_of_its_own():
    old = generator_ab.load_at("HEAD", ("jaxgrid/generator.py",))
    assert old is not generator and old.__name__ == "jaxgrid_generator_at_HEAD"
    assert old.generate is not generator.generate and old.MAX_TRIES == generator.MAX_TRIES
    assert sys.modules["jaxgrid.generator"] is generator  # the working tree's again for everyone else


class _Drawn(typing.NamedTuple):
    grid: jax.Array


def _fake_generator(offset: int):
    """A stand-in with the generator's interface that compiles in a moment: `offset` changes what it draws."""
    return types.SimpleNamespace(generate=lambda key, params: _Drawn(jax.random.randint(key, (3,), 0, 9) + offset))


@pytest.mark.slow  # compiles the harness's loop twice (a few seconds)
def test_a_baseline_that_draws_other_layouts_is_refused(monkeypatch):
    monkeypatch.setattr(generator_ab, "current", _fake_generator(0))
    monkeypatch.setattr(generator_ab, "load_at", lambda ref, files: _fake_generator(0))
    assert len(generator_ab.compare("same", ("goto_goal",), rounds=2, layouts=4, calls=1)) == 2
    monkeypatch.setattr(generator_ab, "load_at", lambda ref, files: _fake_generator(1))
    with pytest.raises(SystemExit, match="different layouts"):
        generator_ab.compare("other", ("goto_goal",), rounds=1, layouts=4, calls=1)


def test_bad_arguments_are_clear_errors(capsys):
    with pytest.raises(SystemExit) as e:
        generator_ab.main(["--baseline", "HEAD", "--rounds", "0"])
    assert e.value.code == 2 and "--rounds must be at least 1" in capsys.readouterr().err
    assert generator_ab.main(["--baseline", "no-such-ref-9a8b", "--tasks", "goto_goal"]) == 2
    assert "no-such-ref-9a8b" in capsys.readouterr().err
