"""Skips for tests that need llama-cpp-python and the embedded model, with the reason."""

from __future__ import annotations

import importlib.util

import pytest


def embedded_model_or_skip():
    """Path of the embedded GGUF file, or skip the test saying what is missing."""
    if importlib.util.find_spec("llama_cpp") is None:
        pytest.skip("llama-cpp-python is not installed (pip install 'jaxgrid-planner[planner]')")
    from planner.models import ModelError, embedded_model_path

    try:
        return embedded_model_path()
    except ModelError as err:
        pytest.skip(str(err))
