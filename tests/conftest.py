"""Shared test setup: helper modules importable by name, and one persistent XLA compilation cache for the
session and its subprocesses. (Layouts several files share come from jaxgrid_layouts.py.)"""

import os
import sys
from pathlib import Path

import jax

# Tests import their helpers (e.g. minigrid_mirror) as top-level modules.
sys.path.insert(0, os.path.dirname(__file__))

# Compiled programs are kept on disk (keyed by program, jax version and flags, so never stale): subprocess tests
# reuse what the session compiled, and a second run of the suite skips most compiles. Set
# JAX_COMPILATION_CACHE_DIR to move it; .cache/ is git-ignored.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parent.parent / ".cache" / "jax-tests"))
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

