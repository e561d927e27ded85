"""One world message in, one feature frame out: the edge's per-image work, without any transport.

``rendered``: camera emulator (render.py) -> tag36h11 detection + IPPE-square PnP (detect.py).
``synthetic``: true projection with noise and coverage-based hiding (synthetic.py).
Both give the same :class:`TagRecord` list stamped with the world message's ``stamp_ns``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.features_wire import TagRecord
from common.rig import FeatureNoise, RigSpec
from common.scenario import PerceptionSpec, Scenario
from perception_edge.synthetic import synthetic_records
from perception_edge.world import WorldView, parse_world

MODES = ("rendered", "synthetic")


@dataclass(frozen=True)
class FrameResult:
    capture_ns: int  # stamp_ns of the world message [ns]
    seq: int  # the world message's seq
    records: tuple[TagRecord, ...]
    render_s: float  # 0 in synthetic mode [s]
    detect_s: float  # detection + PnP (synthetic: projection) [s]


class EdgePipeline:
    """Turns world messages into feature records. ``known_sizes``: tag id -> black-square side [m]
    (from the scenario; ``None`` = trust the sizes in the world message and report every id)."""

    def __init__(
        self,
        mode: str = "rendered",
        spec: PerceptionSpec | None = None,
        known_sizes: Mapping[int, float] | None = None,
        seed: int = 0,
        rig: RigSpec | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.spec = spec or PerceptionSpec()
        self.known_sizes = None if known_sizes is None else {int(k): float(v) for k, v in known_sizes.items()}
        self.rng = np.random.default_rng(seed)
        # the rig's corner and depth noise, on top of what the detector (or the synthetic truth) gives
        self.rig_noise = FeatureNoise(rig, seed) if rig is not None else None
        self.renderer = None
        self.detector = None
        if mode == "rendered":
            from perception_edge.detect import TagDetector
            from perception_edge.render import TagRenderer

            self.renderer = TagRenderer(self.spec, seed=seed)
            self.detector = TagDetector(self.known_sizes)

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, mode: str = "rendered", seed: int | None = None
    ) -> EdgePipeline:
        sizes = {t.id: t.size_m for t in scenario.tags}
        return cls(mode, scenario.perception, sizes, scenario.seed if seed is None else seed, scenario.rig)

    def _rig(self, records) -> tuple[TagRecord, ...]:
        return tuple(records) if self.rig_noise is None else self.rig_noise.apply(records)

    def process(self, world) -> FrameResult:
        """World message (bytes, map or WorldView) -> records. Raises DecodeError if malformed."""
        view = world if isinstance(world, WorldView) else parse_world(world)
        known = None if self.known_sizes is None else self.known_sizes.keys()
        if self.mode == "synthetic":
            t0 = time.perf_counter()
            recs = synthetic_records(view, self.spec, self.rng, known)
            return FrameResult(view.stamp_ns, view.seq, self._rig(recs), 0.0, time.perf_counter() - t0)
        t0 = time.perf_counter()
        image = self.renderer.render(view)
        t1 = time.perf_counter()
        sizes = self.known_sizes if self.known_sizes is not None else {t.tag_id: t.size_m for t in view.tags}
        dets = self.detector.detect(image, view.intrinsics, sizes)
        t2 = time.perf_counter()
        recs = self._rig(d.to_record(view.stamp_ns) for d in dets)
        return FrameResult(view.stamp_ns, view.seq, recs, t1 - t0, t2 - t1)
