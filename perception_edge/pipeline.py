"""One world message in, one feature frame out: the edge's per-image work, without any transport.

``rendered``: camera emulator (render.py) -> tag36h11 detection + IPPE-square PnP (detect.py); a
distorted camera's corners are then undistorted to ideal pixels and its PnP uses the distortion
(undistort.py). ``process_image`` runs the same detector on a real camera's frame (sources.py).
``synthetic``: true projection with noise and coverage-based hiding (synthetic.py).
Both give the same :class:`TagRecord` list stamped with the world message's ``stamp_ns``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.camera import CameraIntrinsics
from common.errors import DecodeError
from common.modes import Perception
from common.rig import RigSpec
from common.scenario import PerceptionSpec, Scenario
from common.wire.features import TagRecord
from perception_edge.noise import FeatureNoise
from perception_edge.synthetic import synthetic_records
from perception_edge.world import WorldView, parse_world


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
        camera: CameraIntrinsics | None = None,
        rig: RigSpec | None = None,
    ):
        self.mode = Perception.parse(mode, "mode")
        self.spec = spec or PerceptionSpec()
        self.known_sizes = None if known_sizes is None else {int(k): float(v) for k, v in known_sizes.items()}
        self.rng = np.random.default_rng(seed)
        # the rig's corner and depth noise, on top of what the detector (or the synthetic truth) gives
        self.rig_noise = FeatureNoise(rig, seed) if rig is not None else None
        # the edge's camera model (a calibration file, the device); None: the world message's intrinsics
        self.camera = camera
        self.last_image: np.ndarray | None = None  # the last observed image (for the images key)
        self.last_camera: CameraIntrinsics | None = None  # the camera of the last rendered image
        self.renderer = None
        self.detector = None
        if self.mode == Perception.RENDERED:
            from perception_edge.detect import TagDetector
            from perception_edge.render import TagRenderer

            self.renderer = TagRenderer(self.spec, seed=seed)
            self.detector = TagDetector(self.known_sizes)

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        mode: str = "rendered",
        seed: int | None = None,
        camera: CameraIntrinsics | None = None,
    ) -> EdgePipeline:
        sizes = {t.id: t.size_m for t in scenario.tags}
        pipe = cls(
            mode, scenario.perception, sizes, scenario.seed if seed is None else seed, camera, scenario.rig
        )
        if pipe.renderer is not None and scenario.intrinsics.distorted:
            # the lens maps take ~0.3-1.2 s to build: at start-up, not on the first (lockstep) frame
            pipe.renderer.lens(scenario.intrinsics)
        return pipe

    def _rig(self, records) -> tuple[TagRecord, ...]:
        """The rig's corner/depth noise on emulated frames (a real camera's frames bring their own)."""
        return tuple(records) if self.rig_noise is None else self.rig_noise.apply(records)

    def process(self, world) -> FrameResult:
        """World message (bytes, map or WorldView) -> records. Raises DecodeError if malformed."""
        view = world if isinstance(world, WorldView) else parse_world(world)
        known = None if self.known_sizes is None else self.known_sizes.keys()
        if self.mode == Perception.SYNTHETIC:
            t0 = time.perf_counter()
            recs = synthetic_records(view, self.spec, self.rng, known)
            return FrameResult(view.stamp_ns, view.seq, self._rig(recs), 0.0, time.perf_counter() - t0)
        t0 = time.perf_counter()
        image = self.renderer.render(view)
        t1 = time.perf_counter()
        sizes = self.known_sizes if self.known_sizes is not None else {t.tag_id: t.size_m for t in view.tags}
        recs = self._rig(self._detect(image, self.camera or view.intrinsics, sizes, view.stamp_ns))
        t2 = time.perf_counter()
        self.last_image, self.last_camera = image, view.intrinsics
        return FrameResult(view.stamp_ns, view.seq, recs, t1 - t0, t2 - t1)

    def process_image(self, image: np.ndarray, capture_ns: int, seq: int = 0) -> FrameResult:
        """A camera's frame (grey or BGR uint8) -> records, with the pipeline's ``camera`` model."""
        if self.detector is None or self.camera is None:
            raise ValueError("process_image needs a rendered-mode pipeline with a camera model")
        h, w = image.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise DecodeError(
                "bad_image", f"frame is {w}x{h}, the camera model {self.camera.width}x{self.camera.height}"
            )
        t0 = time.perf_counter()
        recs = self._detect(image, self.camera, self.known_sizes or {}, capture_ns)
        self.last_image = image
        return FrameResult(int(capture_ns), int(seq), recs, 0.0, time.perf_counter() - t0)

    def _detect(self, image, camera, sizes, capture_ns: int) -> tuple[TagRecord, ...]:
        """Detector + PnP on the observed image; corners undistorted to ideal pixels (undistort.py)."""
        dets = self.detector.detect(image, camera, sizes)
        if camera.distorted:
            from perception_edge.undistort import undistort_detections

            dets = undistort_detections(dets, camera, sizes, self.detector.default_size_m)
        return tuple(d.to_record(capture_ns) for d in dets)
