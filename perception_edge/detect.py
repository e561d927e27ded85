"""tag36h11 detection + PnP: corners, pose and corner depths of every known tag in a grey image.

Detector choice (measured on this machine, 1280x720, four tags, one thread; docs/benchmarks.md):
OpenCV ArUco (DICT_APRILTAG_36h11) without its own corner refinement, driven so that it looks at few
pixels: a whole-image search (1/2 + 1/4 resolution for mid/large tags, full resolution for small
ones) every ``full_every`` frames, and in between only the boxes around last frame's tags, each at a
resolution that brings the tag to ~50-100 px (``_candidates``). Corners are then refined by fitting
the four edges of the black square (refine.py): ~0.03-0.05 px median instead of ~0.2 px (ArUco
CORNER_REFINE_SUBPIX, ~18 ms/frame alone) or ~0.6 px (no refinement). The ArUco-3 mode
(``useAruco3Detection``) was faster still but missed tags in a distance/angle sweep; pupil-apriltags
(AprilTag 3) was not needed (no extra dependency) and would need a corner re-order and -0.5 px.

OpenCV reports corners TL TR BR BL with pixel centres at integer coordinates, the convention of
common/tags.py and of the intrinsics, so no order change or half-pixel shift is needed (AprilTag 3
/ pupil-apriltags would need both: TR TL BL BR order and -0.5 px).

PnP: ``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` with the object points of common/tags.py
(TL (-s/2, s/2, 0), TR, BR, BL), giving R_ct, p_ct and each corner's depth z_i = (R_ct P_i + p_ct)_z.
Tags partly outside the image are not decodable and not reported; tags whose corners lie within
``border_px`` of the image edge are dropped (their quad is cut by the border).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.camera import CameraIntrinsics
from common.features_wire import TagRecord
from common.tags import matrix_to_quat, tag_corners_local
from perception_edge.refine import refine_quads

ARUCO_DICT = cv2.aruco.DICT_APRILTAG_36h11
STRATEGIES = ("tracked", "full")
ROI_GROW, ROI_MARGIN_PX = 0.25, 16.0  # tracked box = last quad's box grown by 25 % of its side + 16 px
LOST_GROW = 0.5  # box of a recently lost tag: grown by 50 % of its side + 16 px
SMALL_PERIMETER_RATE = 0.35  # max perimeter / max(w, h) of the full-res small-tag pass (110 px at 1280)


@dataclass(frozen=True)
class Detection:
    tag_id: int
    corners: np.ndarray  # (4,2) TL TR BR BL [px]
    rotation: np.ndarray  # R_ct (3,3)
    position: np.ndarray  # p_ct (3,) [m]
    corner_depths: np.ndarray  # (4,) z of each corner [m]
    reprojection_px: float  # RMS reprojection error of the PnP pose [px]
    refined: bool  # edge refinement succeeded (else the detector's corners)

    def to_record(self, capture_ns: int) -> TagRecord:
        return TagRecord.from_arrays(
            self.tag_id, capture_ns, self.corners, self.position, matrix_to_quat(self.rotation)
        )


@dataclass
class DetectorStats:
    frames: int = 0
    full_searches: int = 0  # full-resolution whole-image searches
    roi_searches: int = 0  # full-resolution searches around a tag of the previous frame
    unknown_ids: int = 0  # decoded ids not in the known set (dropped)
    unrefined: int = 0  # tags reported with the detector's own corners
    pnp_failures: int = 0
    per_id: dict = field(default_factory=dict)


def _aruco_params(small_only: bool = False, roi: bool = False) -> cv2.aruco.DetectorParameters:
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # refine.py does better, and faster
    if roi:  # the tag is brought to 50-100 px (cells 6-12 px): one threshold window suffices
        p.adaptiveThreshWinSizeMin = p.adaptiveThreshWinSizeMax = 23
        p.minMarkerPerimeterRate = 0.1
    if small_only:  # full-res pass for the tags too small for the half-res pass (side < ~110 px)
        p.adaptiveThreshWinSizeMin, p.adaptiveThreshWinSizeMax = 3, 13
        p.maxMarkerPerimeterRate = SMALL_PERIMETER_RATE
    return p


def _bbox(quad: np.ndarray, grow: float, margin_px: float, w: int, h: int) -> tuple[int, int, int, int]:
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    pad = grow * (hi - lo).max() + margin_px
    x0, y0 = (int(max(0, np.floor(v - pad))) for v in lo)
    x1 = int(min(w, np.ceil(hi[0] + pad) + 1))
    y1 = int(min(h, np.ceil(hi[1] + pad) + 1))
    return x0, y0, x1, y1


class TagDetector:
    """Detects known tag36h11 tags and solves their poses.

    ``known_sizes``: tag id -> side of the black square [m]; ids not in it are dropped. ``None``:
    every decoded id is reported, with the size given to :meth:`detect` (or ``default_size_m``).
    ``strategy``: "tracked" (fast, see :meth:`_candidates`) or "full" (every frame at full resolution).
    """

    def __init__(
        self,
        known_sizes: Mapping[int, float] | None = None,
        border_px: float = 1.0,
        refine: bool = True,
        strategy: str = "tracked",
        full_every: int = 10,
        keep_lost: int = 30,
        default_size_m: float = 0.1,
    ):
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        self.known_sizes = None if known_sizes is None else {int(k): float(v) for k, v in known_sizes.items()}
        dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICT)
        self._aruco = cv2.aruco.ArucoDetector(dictionary, _aruco_params())
        self._aruco_small = cv2.aruco.ArucoDetector(dictionary, _aruco_params(small_only=True))
        self._aruco_roi = cv2.aruco.ArucoDetector(dictionary, _aruco_params(roi=True))
        self.border_px = border_px
        self.refine = refine
        self.strategy = strategy
        self.full_every = max(1, int(full_every))
        self.default_size_m = default_size_m
        self.stats = DetectorStats()
        self.keep_lost = int(keep_lost)
        self._previous: dict[int, np.ndarray] = {}  # tags of the last frame: quad [px]
        self._before: dict[int, np.ndarray] = {}  # the same tags one frame earlier (velocity)
        self._lost: dict[int, tuple[np.ndarray, int]] = {}  # recently lost tags: last quad, frames since
        self._since_full = self.full_every  # first frame: full search

    def _detect_in(
        self, image, found: dict[int, np.ndarray], scale: int = 1, offset=(0, 0), small=False, roi=False
    ):
        """Detect in ``image`` shrunk by ``scale`` (INTER_AREA); quads back in full-res pixels."""
        if min(image.shape[:2]) < 8 * scale:
            return  # an (almost) empty box at the image border
        if scale > 1:
            image = cv2.resize(
                image, (image.shape[1] // scale, image.shape[0] // scale), interpolation=cv2.INTER_AREA
            )
        detector = self._aruco_roi if roi else self._aruco_small if small else self._aruco
        corners, ids, _ = detector.detectMarkers(image)
        if ids is None:
            return
        for i, c in zip(ids.ravel(), corners, strict=True):
            # pixel centres: a shrunk pixel i covers full-res pixels s i .. s i + s - 1 (centre s i + (s-1)/2)
            quad = (c.reshape(4, 2).astype(np.float64) + 0.5) * scale - 0.5 + offset
            found.setdefault(int(i), quad)

    def _candidates(self, image: np.ndarray) -> dict[int, np.ndarray]:
        """Coarse quads by id.

        * search frames (strategy ``full``; ``tracked``: every ``full_every`` frames, when nothing is
          tracked, and in the same frame when a tracked tag is not found in its box): the whole image
          at 1/2 resolution (INTER_AREA; tags of side >= ~40 px), 1/4 resolution (large tags, whose
          cells full-res adaptive thresholds of <= 23 px miss) and full resolution for small tags
          (side <= ~110 px);
        * tracked frames: only inside the box of each of last frame's tags (moved by its last
          frame-to-frame motion, grown by 25 % + 16 px) and of each tag lost in the last
          ``keep_lost`` frames (grown by 50 %), at a resolution that brings the tag to ~50-100 px.
          A new tag shows up within ``full_every`` frames (1/3 s at 30 Hz by default), a tag that
          re-emerges where it was hidden at once.
        """
        found: dict[int, np.ndarray] = {}
        h, w = image.shape
        self._since_full += 1
        if (
            self.strategy == "full"
            or self._since_full >= self.full_every
            or not (self._previous or self._lost)
        ):
            self._search_all(image, found)
            return found
        boxes = [(i, self._predicted(i, q), ROI_GROW) for i, q in self._previous.items()]
        boxes += [(i, q, LOST_GROW) for i, (q, _) in self._lost.items() if i not in self._previous]
        for tag_id, quad, grow in boxes:
            if tag_id in found:
                continue
            x0, y0, x1, y1 = _bbox(quad, grow, ROI_MARGIN_PX, w, h)
            side = float(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1).max())
            scale = 1 if side < 100 else 2 if side < 200 else 4
            self.stats.roi_searches += 1
            self._detect_in(image[y0:y1, x0:x1], found, scale=scale, offset=(x0, y0), roi=True)
        if not self._previous.keys() <= found.keys():  # a tracked tag left its box: search everything now
            self._search_all(image, found)
        return found

    def _search_all(self, image: np.ndarray, found: dict[int, np.ndarray]) -> None:
        self._detect_in(image, found, scale=2)
        self._detect_in(image, found, scale=4)
        self._detect_in(image, found, small=True)
        self._since_full = 0
        self.stats.full_searches += 1

    def _predicted(self, tag_id: int, quad: np.ndarray) -> np.ndarray:
        """Constant-velocity guess of this frame's quad from the last two frames [px]."""
        before = self._before.get(tag_id)
        return quad if before is None else 2.0 * quad - before

    def _remember(self, detections: list[Detection]) -> None:
        """Last frame's tags, and the boxes of tags lost during the last ``keep_lost`` frames (a target
        hidden by an occluder is searched where it disappeared, so it is re-found the frame it re-emerges)."""
        current = {d.tag_id: d.corners for d in detections}
        for tag_id, quad in self._previous.items():
            if tag_id not in current:
                self._lost[tag_id] = (quad, 0)
        self._lost = {
            i: (q, n + 1) for i, (q, n) in self._lost.items() if i not in current and n + 1 <= self.keep_lost
        }
        self._before = {i: q for i, q in self._previous.items() if i in current}
        self._previous = current

    def detect(
        self, image: np.ndarray, intrinsics: CameraIntrinsics, sizes: Mapping[int, float] | None = None
    ) -> list[Detection]:
        """Detections sorted by id. ``image``: uint8 grey (H, W) (BGR is converted)."""
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        sizes = self.known_sizes if self.known_sizes is not None else (sizes or {})
        self.stats.frames += 1
        h, w = image.shape
        K = intrinsics.matrix
        b = self.border_px
        ids, quads = [], []
        for tag_id, quad in sorted(self._candidates(image).items()):
            if self.known_sizes is not None and tag_id not in self.known_sizes:
                self.stats.unknown_ids += 1
                continue
            if np.any(quad < b) or np.any(quad[:, 0] > w - 1 - b) or np.any(quad[:, 1] > h - 1 - b):
                continue  # cut by the image border
            ids.append(tag_id)
            quads.append(quad)
        quads = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)
        refined = np.zeros(len(ids), bool)
        if self.refine and ids:
            quads, refined = refine_quads(image, quads)
            self.stats.unrefined += int((~refined).sum())
        out = []
        for tag_id, q, ok in zip(ids, quads, refined, strict=True):
            det = self._pose(tag_id, q, float(sizes.get(tag_id, self.default_size_m)), K, bool(ok))
            if det is not None:
                out.append(det)
                self.stats.per_id[tag_id] = self.stats.per_id.get(tag_id, 0) + 1
        self._remember(out)
        return out

    def _pose(self, tag_id: int, corners: np.ndarray, size_m: float, K: np.ndarray, refined: bool):
        obj = tag_corners_local(size_m)
        ok, rvec, tvec = cv2.solvePnP(obj, corners.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok or not np.all(np.isfinite(tvec)) or tvec[2, 0] <= 0:
            self.stats.pnp_failures += 1
            return None
        R, _ = cv2.Rodrigues(rvec)
        t = tvec.reshape(3)
        cam = obj @ R.T + t
        proj = cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        rms = float(np.sqrt(np.mean(np.sum((proj - corners) ** 2, axis=1))))
        return Detection(tag_id, corners, R, t, cam[:, 2].copy(), rms, refined)
