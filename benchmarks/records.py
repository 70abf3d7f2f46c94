"""The `--json PATH` output every benchmark script shares: its records, one per table row, as a JSON list."""

from __future__ import annotations

import json
from pathlib import Path


def write_json(path: str | Path, records: list[dict]) -> None:
    """Write `records` to `path` (its folder made if missing) and say so in one line."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(records, indent=1) + "\n")
    print(f"# wrote {len(records)} records to {path}")
