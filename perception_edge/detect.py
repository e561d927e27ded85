"""tag36h11 detection + PnP: corners, pose and corner depths of every tag in a grey image.

Searches, chosen by measurement (docs/benchmarks.md, ``sightline bench perception``):

* **whole-image search** (first frame, when a tracked tag is lost, every frame for strategy
  ``full``): the AprilTag 3 library (``pupil-apriltags``, perception_edge/apriltag.py) at full
  resolution. On the realistic corpus (perception_edge/corpus.py: 12-60 px tags, blur, JPEG,
  gradients, noise) the OpenCV ArUco pyramid this detector used before found 0.58 of the tags (none
  under ~20 px, as on real photographs), AprilTag 3 0.83, at about the same time per frame;
* **tracked frames**: only the box around each of last frame's tags, with OpenCV ArUco at a
  resolution that brings the tag to ~50-100 px (the rig's 84-250 px tags: ~1 ms); a box in which
  ArUco finds nothing is searched by AprilTag 3 too (small or hard tags) before the whole image is;
* **new tags** (every ``full_every`` tracked frames): AprilTag 3 at half resolution on the whole
  image, or at full resolution on one of ``BANDS`` horizontal bands, alternately (``_candidates``).

Corners are then refined by fitting the four edges of the black square (refine.py): ~0.02-0.05 px
on the emulator's frames. For an AprilTag 3 quad both corner sets are solved (IPPE, ~15 us each)
and the library's are kept if their reprojection error is clearly smaller (``PREFER_EDGE_FIT``):
the four corners of a square seen through K have two redundant degrees of freedom, so an edge fit
that slipped (a tiny or steeply tilted tag, whose profiles reach past the quiet zone) shows as an
inconsistent quad. On the realistic corpus
this gives a ~20 % lower median and ~8 % lower p99 corner error than AprilTag 3's own corners.

Conventions: corners TL TR BR BL with pixel centres at integer coordinates (OpenCV, common/tags.py,
the intrinsics). AprilTag 3 reports TR TL BL BR with pixel corners at integers: re-ordered and shifted
by -0.5 px (perception_edge/apriltag.py).

Repeated ids: every tag is reported, including several with the same id (a photograph of many id-0
tags); candidates are kept per physical tag (id + position), not per id. ``DetectorStats`` counts
the frames with a repeated id (``duplicate_id_frames``) and the extra records (``duplicate_records``).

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
from common.tags import matrix_to_quat, tag_corners_local
from common.wire.features import TagRecord
from perception_edge.apriltag import AprilTag3
from perception_edge.refine import refine_quads

ARUCO_DICT = cv2.aruco.DICT_APRILTAG_36h11
STRATEGIES = ("tracked", "full")
ROI_GROW, ROI_MARGIN_PX = 0.25, 16.0  # tracked box = last quad's box grown by 25 % of its side + 16 px
LOST_GROW = 0.5  # box of a recently lost tag: grown by 50 % of its side + 16 px
BANDS = 4  # the periodic search for new tags covers the image at full resolution in 4 band steps
BAND_OVERLAP_PX = 48  # bands overlap by 2 x this: a tag too small for half resolution fits in one [px]
# AprilTag 3's corners replace the edge fit only if their IPPE reprojection error is below 0.7 x the
# fit's (on the rig's sharp frames the fit is ~2x more accurate and both errors are tiny; realistic
# corpus p99 0.42 -> 0.40 px, rig max 0.20 -> 0.13 px against a plain "smaller wins")
PREFER_EDGE_FIT = 0.7
SAME_TAG_FRACTION = 0.3  # two quads of one id whose centres are closer than this x side: one tag


@dataclass(frozen=True)
class Detection:
    tag_id: int
    corners: np.ndarray  # (4,2) TL TR BR BL [px]
    rotation: np.ndarray  # R_ct (3,3)
    position: np.ndarray  # p_ct (3,) [m]
    corner_depths: np.ndarray  # (4,) z of each corner [m]
    reprojection_px: float  # RMS reprojection error of the PnP pose [px]
    # sub-pixel corners: the edge fit, or AprilTag 3's where they fit the pose better (False: the edge
    # fit failed and these are the search's own corners)
    refined: bool

    def to_record(self, capture_ns: int) -> TagRecord:
        return TagRecord.from_arrays(
            self.tag_id, capture_ns, self.corners, self.position, matrix_to_quat(self.rotation)
        )


@dataclass
class DetectorStats:
    frames: int = 0
    full_searches: int = 0  # whole-image searches at full resolution
    new_tag_searches: int = 0  # periodic searches for new tags (half resolution, or one band)
    roi_searches: int = 0  # searches around a tag of the previous frame
    roi_apriltag: int = 0  # of which also searched by AprilTag 3 (ArUco found nothing in the box)
    unknown_ids: int = 0  # decoded ids not in the known set (dropped)
    unrefined: int = 0  # tags reported with the detector's own corners (refinement failed)
    apriltag_corners: int = 0  # refined, but AprilTag 3's own corners fitted the pose better
    pnp_failures: int = 0
    duplicate_id_frames: int = 0  # frames in which some id was reported more than once
    duplicate_records: int = 0  # records beyond the first of their id in their frame
    per_id: dict = field(default_factory=dict)


def _aruco_params() -> cv2.aruco.DetectorParameters:
    """ArUco for a box in which the tag was brought to 50-100 px (cells 6-12 px)."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # refine.py does better, and faster
    p.adaptiveThreshWinSizeMin = p.adaptiveThreshWinSizeMax = 23  # one threshold window suffices
    p.minMarkerPerimeterRate = 0.1
    return p


def _bbox(quad: np.ndarray, grow: float, margin_px: float, w: int, h: int) -> tuple[int, int, int, int]:
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    pad = grow * (hi - lo).max() + margin_px
    x0, y0 = (int(max(0, np.floor(v - pad))) for v in lo)
    x1 = int(min(w, np.ceil(hi[0] + pad) + 1))
    y1 = int(min(h, np.ceil(hi[1] + pad) + 1))
    return x0, y0, x1, y1


def _max_side(quad: np.ndarray) -> float:
    return float(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1).max())


def _same_tag_moved(last: np.ndarray, now: np.ndarray) -> bool:
    """``now`` is where the tag seen at ``last`` one frame earlier went (its centre is in the tracked box)."""
    x0, y0, x1, y1 = _bbox(last, ROI_GROW, ROI_MARGIN_PX, 1 << 30, 1 << 30)
    u, v = now.mean(axis=0)
    return bool(x0 <= u < x1 and y0 <= v < y1)


def _same_tag(a: np.ndarray, b: np.ndarray) -> bool:
    """Two quads of one id are the same physical tag if their centres nearly coincide."""
    return bool(np.linalg.norm(a.mean(axis=0) - b.mean(axis=0)) < SAME_TAG_FRACTION * _max_side(a))


@dataclass
class _Candidate:
    tag_id: int
    quad: np.ndarray  # (4,2) TL TR BR BL [px]
    subpixel: bool  # AprilTag 3's refined corners (else ArUco's coarse ones)


class TagDetector:
    """Detects tag36h11 tags and solves their poses.

    ``known_sizes``: tag id -> side of the black square [m]; ids not in it are dropped. ``None``:
    every decoded id is reported, with the size given to :meth:`detect` (or ``default_size_m``).
    ``strategy``: "tracked" (fast, see :meth:`_candidates`) or "full" (whole image every frame).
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
        self._aruco_roi = cv2.aruco.ArucoDetector(dictionary, _aruco_params())
        self._apriltag = AprilTag3()
        self._apriltag_half = AprilTag3(quad_decimate=2.0)
        self._band = 0  # next full-resolution band of the periodic search
        self._periodic = 0  # periodic searches so far (even: half resolution, odd: a band)
        self.border_px = border_px
        self.refine = refine
        self.strategy = strategy
        self.full_every = max(1, int(full_every))
        self.default_size_m = default_size_m
        self.stats = DetectorStats()
        self.keep_lost = int(keep_lost)
        self._previous: list[tuple[int, np.ndarray]] = []  # tags of the last frame: (id, quad [px])
        self._before: list[np.ndarray | None] = []  # each of them one frame earlier (velocity), or None
        self._lost: list[tuple[int, np.ndarray, int]] = []  # recently lost tags: id, last quad, frames since
        self._since_full = self.full_every  # first frame: full search

    @staticmethod
    def _add(found: list[_Candidate], cand: _Candidate) -> None:
        for i, c in enumerate(found):
            if c.tag_id == cand.tag_id and _same_tag(c.quad, cand.quad):
                if cand.subpixel and not c.subpixel:
                    found[i] = cand  # keep the better corners of the same tag
                return
        found.append(cand)

    def _apriltag_in(self, image: np.ndarray, found: list[_Candidate], offset=(0, 0)) -> int:
        quads = self._apriltag.detect_quads(image)
        for tag_id, quad in quads:
            self._add(found, _Candidate(tag_id, quad + offset, True))
        return len(quads)

    def _aruco_in(self, image: np.ndarray, found: list[_Candidate], scale: int, offset) -> int:
        """ArUco in ``image`` shrunk by ``scale`` (INTER_AREA); quads back in full-res pixels."""
        if min(image.shape[:2]) < 8 * scale:
            return 0  # an (almost) empty box at the image border
        if scale > 1:
            image = cv2.resize(
                image, (image.shape[1] // scale, image.shape[0] // scale), interpolation=cv2.INTER_AREA
            )
        corners, ids, _ = self._aruco_roi.detectMarkers(image)
        if ids is None:
            return 0
        for i, c in zip(ids.ravel(), corners, strict=True):
            # pixel centres: a shrunk pixel i covers full-res pixels s i .. s i + s - 1 (centre s i + (s-1)/2)
            quad = (c.reshape(4, 2).astype(np.float64) + 0.5) * scale - 0.5 + offset
            self._add(found, _Candidate(int(i), quad, False))
        return len(ids)

    def _candidates(self, image: np.ndarray) -> list[_Candidate]:
        """Coarse quads, one per physical tag (ids may repeat).

        * whole-image search (strategy ``full``; ``tracked``: when nothing is tracked, and in the
          same frame when a tracked tag is not found in its box): AprilTag 3 on the whole image at
          full resolution;
        * tracked frames: only inside the box of each of last frame's tags (moved by its last
          frame-to-frame motion, grown by 25 % + 16 px) and of each tag lost in the last
          ``keep_lost`` frames (grown by 50 %): ArUco at a resolution that brings the tag to
          ~50-100 px, then AprilTag 3 at full resolution if ArUco found nothing there;
        * and every ``full_every`` frames, for new tags, alternately: AprilTag 3 on the whole
          image at half resolution (tags of >= ~15-25 px), or on the next of ``BANDS`` overlapping
          horizontal bands at full resolution (small tags). Each costs ~1/4 of a full-resolution
          search (the deadline of that frame, not only the median). A new tag shows up within
          2 x ``full_every`` frames (2/3 s at 30 Hz by default), a small one within 2 x ``BANDS`` x
          that; a tag that re-emerges where it was hidden at once.
        """
        found: list[_Candidate] = []
        h, w = image.shape
        self._since_full += 1
        if self.strategy == "full" or not (self._previous or self._lost):
            self._search_all(image, found)
            return found
        boxes = [(i, self._predicted(k), ROI_GROW, True) for k, (i, _q) in enumerate(self._previous)]
        boxes += [(i, q, LOST_GROW, False) for i, q, _n in self._lost]
        all_tracked_found = True
        for tag_id, quad, grow, tracked in boxes:
            x0, y0, x1, y1 = _bbox(quad, grow, ROI_MARGIN_PX, w, h)
            if self._has(found, tag_id, (x0, y0, x1, y1)):
                continue
            side = _max_side(quad)
            scale = 1 if side < 100 else 2 if side < 200 else 4
            self.stats.roi_searches += 1
            roi = image[y0:y1, x0:x1]
            self._aruco_in(roi, found, scale, (x0, y0))
            if not self._has(found, tag_id, (x0, y0, x1, y1)):
                self.stats.roi_apriltag += 1
                self._apriltag_in(roi, found, (x0, y0))
            if tracked and not self._has(found, tag_id, (x0, y0, x1, y1)):
                all_tracked_found = False
        if not all_tracked_found:  # a tracked tag left its box: search everything now
            self._search_all(image, found)
        elif self._since_full >= self.full_every:
            self._search_new(image, found)
        return found

    @staticmethod
    def _has(found: list[_Candidate], tag_id: int, box: tuple[int, int, int, int]) -> bool:
        x0, y0, x1, y1 = box
        for c in found:
            if c.tag_id == tag_id:
                u, v = c.quad.mean(axis=0)
                if x0 <= u < x1 and y0 <= v < y1:
                    return True
        return False

    def _search_all(self, image: np.ndarray, found: list[_Candidate]) -> None:
        self._apriltag_in(image, found)
        self._since_full = 0
        self.stats.full_searches += 1

    def _search_new(self, image: np.ndarray, found: list[_Candidate]) -> None:
        """Alternately the whole image at half resolution and the next band at full (see _candidates)."""
        if self._periodic % 2 == 0:
            for tag_id, quad in self._apriltag_half.detect_quads(image):
                self._add(found, _Candidate(tag_id, quad, True))
        else:
            h = image.shape[0]
            step = -(-h // BANDS)
            y0 = max(0, self._band * step - BAND_OVERLAP_PX)
            y1 = min(h, (self._band + 1) * step + BAND_OVERLAP_PX)
            self._apriltag_in(image[y0:y1], found, (0, y0))
            self._band = (self._band + 1) % BANDS
        self._periodic += 1
        self._since_full = 0
        self.stats.new_tag_searches += 1

    def _predicted(self, k: int) -> np.ndarray:
        """Constant-velocity guess of this frame's quad of previous tag ``k`` from the last two frames [px]."""
        quad, before = self._previous[k][1], self._before[k]
        return quad if before is None else 2.0 * quad - before

    def _remember(self, detections: list[Detection]) -> None:
        """Last frame's tags, and the boxes of tags lost during the last ``keep_lost`` frames (a target
        hidden by an occluder is searched where it disappeared, so it is re-found the frame it re-emerges).
        A tag of this frame is the same as one of the last frame if it has its id and lies in its box."""
        current = [(d.tag_id, d.corners) for d in detections]
        before: list[np.ndarray | None] = []
        matched = set()
        for tag_id, quad in current:
            prev = None
            for k, (pid, pquad) in enumerate(self._previous):
                if k not in matched and pid == tag_id and _same_tag_moved(pquad, quad):
                    prev = pquad
                    matched.add(k)
                    break
            before.append(prev)
        lost = [(i, q, n + 1) for i, q, n in self._lost]
        lost += [(i, q, 1) for k, (i, q) in enumerate(self._previous) if k not in matched]
        self._lost = [
            (i, q, n)
            for i, q, n in lost
            if n <= self.keep_lost and not any(ci == i and _same_tag_moved(q, cq) for ci, cq in current)
        ]
        self._before = before
        self._previous = current

    def detect(
        self, image: np.ndarray, intrinsics: CameraIntrinsics, sizes: Mapping[int, float] | None = None
    ) -> list[Detection]:
        """Detections sorted by id (then by image position). ``image``: uint8 grey (H, W) (BGR is
        converted). Several tags of one id are all reported."""
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        sizes = self.known_sizes if self.known_sizes is not None else (sizes or {})
        self.stats.frames += 1
        h, w = image.shape
        K = intrinsics.matrix
        b = self.border_px
        kept: list[_Candidate] = []
        for c in self._candidates(image):
            if self.known_sizes is not None and c.tag_id not in self.known_sizes:
                self.stats.unknown_ids += 1
                continue
            q = c.quad
            if np.any(q < b) or np.any(q[:, 0] > w - 1 - b) or np.any(q[:, 1] > h - 1 - b):
                continue  # cut by the image border
            kept.append(c)
        kept.sort(key=lambda c: (c.tag_id, float(c.quad[:, 1].mean()), float(c.quad[:, 0].mean())))
        quads = np.asarray([c.quad for c in kept], dtype=np.float64).reshape(-1, 4, 2)
        refined = np.zeros(len(kept), bool)
        if self.refine and kept:
            quads, refined = refine_quads(image, quads)
            self.stats.unrefined += int((~refined).sum())
        out = []
        for c, q, ok in zip(kept, quads, refined, strict=True):
            size = float(sizes.get(c.tag_id, self.default_size_m))
            det = self._pose(c.tag_id, q, size, K, bool(ok))
            if ok and c.subpixel:  # the library's corners if clearly the more consistent view of a square
                raw = self._pose(c.tag_id, c.quad, size, K, True)
                if raw is not None and (
                    det is None or raw.reprojection_px < PREFER_EDGE_FIT * det.reprojection_px
                ):
                    det = raw
                    self.stats.apriltag_corners += 1
            if det is not None:
                out.append(det)
                self.stats.per_id[c.tag_id] = self.stats.per_id.get(c.tag_id, 0) + 1
        n_ids = len({d.tag_id for d in out})
        if n_ids < len(out):
            self.stats.duplicate_id_frames += 1
            self.stats.duplicate_records += len(out) - n_ids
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
