"""The original's 15 prompt-test scenes (SPEC Part B 6.4) as project data.

Scene texts live in `planner/data/paper/<id>.txt` in the exact SPEC Part B 2 format
(capitalised, as the original's llmtest.py held them); `expected.json` holds each
scene's shortest plan and any equally short alternatives.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

DATA_DIR = Path(__file__).parent / "data" / "paper"


@dataclass(frozen=True)
class PaperScene:
    """One test scene: its text, the expected plan, other accepted plans, and whether the paper scored it."""

    id: str
    text: str
    expected: tuple[str, ...]
    also_accepted: tuple[tuple[str, ...], ...]
    scored_by_paper: bool

    def matches(self, steps) -> bool:
        """Exact match with the expected plan or an accepted alternative."""
        steps = tuple(steps or ())
        return steps == self.expected or steps in self.also_accepted


@lru_cache(maxsize=1)
def paper_scenes() -> tuple[PaperScene, ...]:
    """All 15 scenes, in the original's order."""
    index = json.loads((DATA_DIR / "expected.json").read_text())
    scored = set(index["scored_by_paper"])
    return tuple(
        PaperScene(
            id=scene_id,
            text=(DATA_DIR / f"{scene_id}.txt").read_text().strip(),
            expected=tuple(entry["plan"]),
            also_accepted=tuple(tuple(plan) for plan in entry["also_accepted"]),
            scored_by_paper=scene_id in scored,
        )
        for scene_id, entry in index["scenes"].items()
    )
