"""The Python snippets of README.md and docs/USAGE.md run as written (each in a fresh namespace)."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"```python\n(.*?)```", re.S)
NEEDS = {"stable_baselines3": "the sb3 extra", "gymnasium": "the gym extra"}  # what a snippet may import


def snippets():
    for doc in ("README.md", "docs/USAGE.md"):
        for i, code in enumerate(BLOCK.findall((ROOT / doc).read_text())):
            yield pytest.param(code, id=f"{doc}#{i}")


def test_the_docs_have_snippets():
    assert len(list(snippets())) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("code", list(snippets()))
def test_snippet_runs(code, capsys):
    for module, extra in NEEDS.items():
        if re.search(rf"\b(import|from) {module}\b", code) and importlib.util.find_spec(module) is None:
            pytest.skip(f"needs {extra}")
    exec(compile(code, "<snippet>", "exec"), {"__name__": "__snippet__"})
