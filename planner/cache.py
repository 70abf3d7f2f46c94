"""A persistent plan cache: one JSON file per key, so repeated scenes cost nothing.

The key is a sha256 over everything that can change a plan: the canonical scene text
(which holds the mission), the mission, the model file's hash, the prompt version,
the grammar text and the decoding parameters. Writes are atomic (write, then rename),
so concurrent processes never see half a file; an unreadable entry counts as a miss, and a
write that fails (`put` returns False) loses the entry, never the plan.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict
from pathlib import Path

from planner.base import PlanResult


def default_cache_dir() -> Path:
    """$JAXGRID_PLANNER_CACHE, else $XDG_CACHE_HOME/jaxgrid-planner/plans, else ~/.cache/..."""
    if os.environ.get("JAXGRID_PLANNER_CACHE"):
        return Path(os.environ["JAXGRID_PLANNER_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "jaxgrid-planner" / "plans"


def plan_key(canonical_scene: str, mission: str, model_sha256: str, prompt_version: str, grammar: str | None, params: dict) -> str:
    """Hex sha256 of the cache inputs (JSON with sorted keys, so the order of params does not matter)."""
    payload = {
        "scene": canonical_scene,
        "mission": mission,
        "model_sha256": model_sha256,
        "prompt_version": prompt_version,
        "grammar": grammar,
        "params": params,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


class PlanCache:
    """Plans on disk under `directory/<key[:2]>/<key>.json`."""

    def __init__(self, directory: str | Path | None = None):
        self.directory = Path(directory) if directory is not None else default_cache_dir()

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> PlanResult | None:
        try:
            record = json.loads(self._path(key).read_text())
            steps = record["steps"]
            return PlanResult(
                steps=tuple(steps) if steps is not None else None,
                raw_text=record["raw_text"],
                path=record["path"],
                latency_s=record["latency_s"],
                attempts=record["attempts"],
                tokens_generated=record["tokens_generated"],
                failures=tuple(record["failures"]),
                error=record["error"],
                cached=True,
                llm_decisions=record.get("llm_decisions"),
            )
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def unwritable(self) -> str | None:
        """Why plans cannot be stored here (one line), or None when a scratch file can be written."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.directory, suffix=".tmp")
            os.close(fd)
            os.unlink(tmp)
        except OSError as err:
            return f"cannot write {self.directory}: {err.strerror or err}"
        return None

    def put(self, key: str, result: PlanResult) -> bool:
        """Store a plan; False (and nothing stored) when the directory cannot be written: a cache
        that fails must not lose the plan it was handed."""
        record = asdict(result)
        record.pop("extra", None)
        record["cached"] = False
        path = self._path(key)
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "w") as handle:
                json.dump(record, handle)
            os.replace(tmp, path)
        except OSError:
            if tmp is not None and os.path.exists(tmp):
                os.unlink(tmp)
            return False
        return True
