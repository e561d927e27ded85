"""How run summaries are written as JSON (numpy scalars and arrays, paths, enums)."""

from __future__ import annotations


def _json_default(o):
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)
