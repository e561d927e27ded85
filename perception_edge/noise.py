"""The rig model's corner and depth noise (common/rig.py), as the edge applies it to its TagRecords."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.rig import STREAM_EDGE_NOISE, RigSpec, rig_rng


class FeatureNoise:
    """Seeded corner noise [px] and relative PnP depth noise, applied to the edge's TagRecords."""

    def __init__(self, rig: RigSpec, seed: int):
        self.corner_px = rig.corner_noise_px
        self.depth_rel = rig.depth_noise_rel
        self.rng = rig_rng(seed, STREAM_EDGE_NOISE)

    @property
    def active(self) -> bool:
        return self.corner_px > 0.0 or self.depth_rel > 0.0

    def apply(self, records: Sequence) -> tuple:
        """Noisy copies of ``records`` (TagRecord): corners + N(0, s^2) per coordinate, the pose's
        translation scaled by (1 + N(0, r^2)) per tag (the depth of every corner scales with it)."""
        if not self.active:
            return tuple(records)
        from common.wire.features import TagRecord

        out = []
        for r in records:
            c = np.asarray(r.corners, dtype=float) + self.rng.normal(0.0, self.corner_px, (4, 2))
            scale = 1.0 + float(np.clip(self.rng.normal(0.0, self.depth_rel), -0.5, 0.5))
            p = np.asarray(r.position, dtype=float) * scale
            out.append(TagRecord.from_arrays(r.tag_id, r.capture_ns, c, p, r.quaternion))
        return tuple(out)
