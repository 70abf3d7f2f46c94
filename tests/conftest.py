"""Shared test setup: helper modules importable by name, and one persistent XLA compilation cache for the
subprocesses the tests start. (Layouts several files share come from jaxgrid_layouts.py.)"""

import os
import sys
from pathlib import Path

# XLA:CPU's LLVM backend at optimisation level 0: the suite compiles far more than it runs, and level 0 compiles
# about twice as fast (docs/PERFORMANCE.md, "Test-suite time"). Set here, before JAX makes its CPU client, for the
# session and the subprocesses that inherit the environment; a level already in XLA_FLAGS is kept.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

import jax  # noqa: E402

# Tests import their helpers (e.g. minigrid_mirror) as top-level modules.
sys.path.insert(0, os.path.dirname(__file__))

# Compiled programs are kept on disk (keyed by program, jax version and flags, so never stale): a CLI test's
# subprocesses (a run, then its resume) reuse each other's compiles, and a second run of the suite skips most.
# The pytest processes only read it: serialising executables in a process that has compiled hundreds of programs
# crashed the whole session once (a segfault in jax 0.10.2's cache write, CI 2026-12-17), which costs every test
# after it, where a crash in a subprocess fails one test. Set JAX_COMPILATION_CACHE_DIR to move it; .cache/ is
# git-ignored.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parent.parent / ".cache" / "jax-tests"))
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", float("inf"))  # read, never write (see above)

