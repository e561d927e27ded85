"""How run summaries are written as JSON (numpy scalars and arrays, paths, enums)."""

from __future__ import annotations

import json
from pathlib import Path


def json_default(o):
    """What json cannot encode itself: numbers (numpy scalars) as floats, the rest as its str."""
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)


def write_summary(path: str | Path, summary: dict) -> Path:
    """Write ``summary`` to ``path`` (its folder created), indented; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=1, default=json_default))
    return path
