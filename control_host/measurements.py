"""One feature frame's tag records as the EKF's measurements eta_bar = (u, v, z) per corner.

``measure``: corners [px] and the depth of each corner from the record's PnP pose and the scenario's tag
size (``corner_depths``, common/wire/features.py) [m]. A tag the scenario does not know is flagged
``unknown_tag:<id>`` and skipped; a malformed or non-finite record, or a corner at or behind the camera,
makes the frame unusable (the core then commands zero, ``nonfinite_input``).
``repeated_ids``: ids reported more than once in the frame (several physical tags with one id) are
ambiguous: the core does not measure them and holds still if the control law uses them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Mapping, Sequence

import numpy as np

from common.wire.features import TagRecord, corner_depths


def measure(
    records: Sequence[TagRecord], sizes: Mapping[int, float], flags: list[str]
) -> tuple[dict[int, np.ndarray], bool]:
    """({tag id: (4,3) eta_bar [px, px, m]}, True if a record was unusable); appends ``unknown_tag:<id>``."""
    meas: dict[int, np.ndarray] = {}
    bad = False
    for rec in records:
        size = sizes.get(rec.tag_id)
        if size is None:
            flags.append(f"unknown_tag:{rec.tag_id}")
            continue
        try:
            corners = np.asarray(rec.corners, dtype=float).reshape(4, 2)  # [px]
            depth = np.asarray(corner_depths(rec, size), dtype=float).reshape(4)  # [m]
        except Exception:  # a malformed record: count it, never crash
            bad = True
            continue
        if not (np.all(np.isfinite(corners)) and np.all(np.isfinite(depth))) or np.any(depth <= 0.0):
            bad = True
            continue
        meas[rec.tag_id] = np.column_stack((corners, depth))
    return meas, bad


def repeated_ids(records: Sequence[TagRecord], known: Collection[int]) -> list[int]:
    """The ``known`` ids that appear more than once in ``records``, sorted."""
    counts = Counter(int(r.tag_id) for r in records)
    return sorted(i for i, n in counts.items() if n > 1 and i in known)
