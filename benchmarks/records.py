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


def report(records: list[dict], print_table, json_path: str | Path | None) -> int:
    """How an A/B script ends: its table printed, its records written where `--json` asked; exit status 0."""
    print_table(records)
    if json_path:
        write_json(json_path, records)
    return 0
