"""``sightline bag filter`` and ``sightline bag merge``: new bags from parts of existing ones.

Both re-write the selected raw samples through :class:`BagWriter`, so the output is a complete
Sightline bag: the payloads, attachments, ``log_time`` and ``publish_time`` of every sample exactly as
recorded, sequences renumbered per key, the Foxglove views derived again, fresh per-key counts. The
first source's ``sightline`` header (plus ``derived_from``, ``derived_by``) and its
``sightline.scenario`` record are carried over; a ``sightline.edit`` record says what was selected.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from pathlib import Path

from common.errors import BagError, InvalidArgumentError
from common.recording.bag import BagReader, BagWriter
from common.recording.format import SCENARIO_METADATA

EDIT_METADATA = "sightline.edit"


def _check_output(out: Path, sources: Sequence[Path]) -> None:
    for s in sources:
        if Path(s).resolve() == out.resolve():
            raise BagError(str(out), "output must differ from every input")


def _writer(out: Path, first: BagReader, sources: Sequence[Path], tool: str) -> BagWriter:
    header = dict(first.info)
    header.pop("created_ns", None)
    header.update({"derived_from": " ".join(str(s) for s in sources), "derived_by": f"sightline bag {tool}"})
    foxglove = any(c.metadata.get("role") == "derived" for c in first.channels.values())
    w = BagWriter(out, header, foxglove_channels=foxglove)
    if SCENARIO_METADATA in first.metadata:
        w.add_metadata(SCENARIO_METADATA, first.metadata[SCENARIO_METADATA])
    return w


def filter_bag(
    src,
    out,
    keys: Sequence[str] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
) -> dict[str, int]:
    """Copy the samples of ``keys`` (key expressions, None = all) whose log time lies in
    [start, end) seconds from the bag's first message into ``out``; returns the per-key counts."""
    src, out = Path(src), Path(out)
    _check_output(out, [src])
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise InvalidArgumentError("--end", f"must be after --start ({start_s} s), got {end_s} s")
    with BagReader(src) as r:
        t0 = r.start_ns
        lo = None if start_s is None else t0 + int(start_s * 1e9)
        hi = None if end_s is None else t0 + int(end_s * 1e9)
        w = _writer(out, r, [src], "filter")
        ok = False
        try:
            for m in r.messages(keys, lo, hi):
                w.write(m.key, m.payload, m.log_time_ns, m.publish_time_ns, m.attachment)
            ok = True
        finally:
            edit = {"tool": "filter", "source": str(src), "keys": " ".join(keys or ["**"])}
            edit.update({"start_s": str(start_s or 0.0), "end_s": "" if end_s is None else str(end_s)})
            w.add_metadata(EDIT_METADATA, edit)
            counts = w.close({"reason": "filter" if ok else "error"})
    return counts


def merge_bags(sources: Sequence, out, keys: Sequence[str] | None = None) -> dict[str, int]:
    """Merge the samples of several bags into ``out`` in log-time order (samples of the same key from
    two bags interleave by time); returns the per-key counts."""
    sources = [Path(s) for s in sources]
    if len(sources) < 2:
        raise InvalidArgumentError("files", "merge needs at least two bags")
    out = Path(out)
    _check_output(out, sources)
    readers = [BagReader(s) for s in sources]
    try:
        w = _writer(out, readers[0], sources, "merge")
        ok = False
        try:
            streams = [r.messages(keys) for r in readers]
            for m in heapq.merge(*streams, key=lambda m: m.log_time_ns):
                w.write(m.key, m.payload, m.log_time_ns, m.publish_time_ns, m.attachment)
            ok = True
        finally:
            w.add_metadata(
                EDIT_METADATA,
                {"tool": "merge", "sources": " ".join(map(str, sources)), "keys": " ".join(keys or ["**"])},
            )
            counts = w.close({"reason": "merge" if ok else "error"})
    finally:
        for r in readers:
            r.close()
    return counts
