"""Shared test setup: helper modules importable by name, and one persistent XLA compilation cache for the
subprocesses the tests start. (Layouts several files share come from jaxgrid_layouts.py.)"""

import importlib.metadata
import os
import sys
from pathlib import Path

# XLA:CPU compiling fast: the suite compiles far more than it runs. LLVM at optimisation level 0 compiles about twice
# as fast, and the classic fusion emitters instead of the newer MLIR ones about twice as fast again, though the
# programs then run slower (docs/PERFORMANCE.md, "Test-suite time" and "The tests without XLA's fusion emitters").
# Set here, before JAX makes its CPU client, for the session and the subprocesses that inherit the environment; a
# setting already in XLA_FLAGS is kept.
FAST_COMPILE_FLAGS = {"xla_backend_optimization_level": "0"}
# An XLA flag a jaxlib does not know aborts the process, so the emitters' flag only where it was checked (0.10).
if tuple(int(p) for p in importlib.metadata.version("jaxlib").split(".")[:2]) >= (0, 10):
    FAST_COMPILE_FLAGS["xla_cpu_use_fusion_emitters"] = "false"
for _flag, _value in FAST_COMPILE_FLAGS.items():
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_flag}={_value}".strip()

import jax  # noqa: E402

# Tests import their helpers (e.g. minigrid_mirror) as top-level modules.
sys.path.insert(0, os.path.dirname(__file__))

# Compiled programs are kept on disk (keyed by program, jax version and flags, so never stale) and shared by every
# process of the run: the two pytest workers and the subprocesses the tests start (a CLI run, then its resume, compile
# the same programs; so do the workers' many single-op programs). Every program is written, however fast it compiled
# (minimum compile time 0: most are eager single ops, ~10-20 ms each, and every process compiles the same ones;
# docs/PERFORMANCE.md, "The tests without XLA's fusion emitters"). The pytest processes once only read it, after a
# crash in XLA's compile (CI 2026-12-17) first blamed on the cache write; it was the mapping limit below. Set
# JAX_COMPILATION_CACHE_DIR to move it; .cache/ is git-ignored.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parent.parent / ".cache" / "jax-tests"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # for the subprocesses
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


# Every XLA:CPU executable a process keeps holds memory mappings of its own (about 5,000 for test_ppo_train.py's
# programs), and Linux refuses a process more than vm.max_map_count of them (65,530 by default); past that, XLA's
# next compile dies in a segfault. One process running the whole suite got there at 86% (2026-12-20; a CI run crashed
# the same way on 2026-12-17). So between test files, once the count passes a third of the limit, the compiled
# programs are dropped: the files after it recompile what they share with earlier ones, and no process nears the limit.
_MAPS = Path("/proc/self/maps")
_MAX_MAP_COUNT = Path("/proc/sys/vm/max_map_count")


def memory_mappings() -> int | None:
    """This process's count of memory mappings, or None where /proc does not say (not Linux)."""
    try:
        with _MAPS.open() as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def _map_limit() -> int:
    try:
        return int(_MAX_MAP_COUNT.read_text())
    except (OSError, ValueError):
        return 65530


MAPPINGS_BEFORE_CLEARING = _map_limit() // 3


def pytest_runtest_teardown(item, nextitem):
    if nextitem is not None and nextitem.path == item.path:
        return
    count = memory_mappings()
    if count is not None and count > MAPPINGS_BEFORE_CLEARING:
        jax.clear_caches()
