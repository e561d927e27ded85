"""Synthetic perception: the true tag corners and poses, with pixel noise and occlusion, no rendering.

What a detector would report, decided geometrically from the world message (Section V.A.2):

* a tag is reported only if all four black-square corners are in front of the camera (z > near), in
  the image (``margin_px`` inside), its printed face points to the camera and its shortest side is at
  least ``min_side_px``;
* a tag is hidden when the nearer tags (by centre depth; their whole printed extent, white quiet zone
  included, back faces too) cover more than ``PerceptionSpec.hide_fraction`` of its black square's
  image area. Coverage = area(P_T ∩ (∪ O_j)) / area(P_T), exact for one occluder
  (cv2.intersectConvexConvex), rasterised on a 256-cell grid for the union of several;
* reported corners = true projection + N(0, pixel_noise^2) per coordinate [px]; pose = the true
  pose of the tag in the camera frame (what PnP would give without noise).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from common.scenario import PerceptionSpec
from common.wire.features import TagRecord
from perception_edge.world import CameraTag, WorldView, parse_world

NEAR_M = 0.02  # corners nearer than this are "behind the camera" [m]
MIN_SIDE_PX = 10.0  # smaller tags are not decodable [px]
MARGIN_PX = 1.0  # corners must lie this far inside the image [px]
_GRID = 256  # rasterisation cells across the target's bounding box


@dataclass(frozen=True)
class TagVisibility:
    tag: CameraTag
    corners_px: np.ndarray | None  # (4,2) true projection of the black square, None if behind
    covered: float  # fraction of the black square's image area hidden by nearer tags [0..1]
    in_view: bool  # fully inside the image, in front, facing the camera, large enough

    def visible(self, hide_fraction: float) -> bool:
        return self.in_view and self.covered <= hide_fraction


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def covered_fraction(target: np.ndarray, occluders: Iterable[np.ndarray]) -> float:
    """Fraction of the convex polygon ``target`` (N,2) [px] covered by the union of convex ``occluders``."""
    area = _polygon_area(target)
    if area <= 1e-9:
        return 1.0
    t32 = np.ascontiguousarray(target, dtype=np.float32)
    pieces = []
    for occ in occluders:
        inter_area, inter = cv2.intersectConvexConvex(t32, np.ascontiguousarray(occ, dtype=np.float32))
        if inter_area > 1e-9 and inter is not None:
            pieces.append((inter_area, inter.reshape(-1, 2)))
    if not pieces:
        return 0.0
    if len(pieces) == 1:
        return min(1.0, pieces[0][0] / area)
    lo = target.min(axis=0)
    scale = _GRID / max(float(np.ptp(target[:, 0])), float(np.ptp(target[:, 1])), 1e-9)
    shift = 4  # fillPoly sub-pixel bits

    def raster(poly):
        pts = np.round((poly - lo) * scale * (1 << shift)).astype(np.int32)
        m = np.zeros((_GRID + 2, _GRID + 2), np.uint8)
        cv2.fillPoly(m, [pts], 1, lineType=cv2.LINE_8, shift=shift)
        return m

    t_mask = raster(target)
    cover = np.zeros_like(t_mask)
    for _, poly in pieces:
        cover |= raster(poly)
    return min(1.0, float((cover & t_mask).sum()) / max(1.0, float(t_mask.sum())))


def tag_visibility(
    view: WorldView, margin_px: float = MARGIN_PX, min_side_px: float = MIN_SIDE_PX
) -> list[TagVisibility]:
    """Projection, in-view test and coverage by nearer tags for every tag of the world view."""
    intr = view.intrinsics
    projected = {}
    for tag in view.tags:
        in_front = bool(np.all(tag.corners[:, 2] > NEAR_M))
        corners = intr.project_unchecked(tag.corners) if in_front else None
        printed = intr.project_unchecked(tag.printed) if np.all(tag.printed[:, 2] > NEAR_M) else None
        projected[tag.tag_id] = (corners, printed)
    out = []
    for tag in view.tags:
        corners, _ = projected[tag.tag_id]
        if corners is None:
            out.append(TagVisibility(tag, None, 1.0, False))
            continue
        sides = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        in_view = bool(
            np.all(intr.in_image(corners, margin_px)) and tag.faces_camera() and sides.min() >= min_side_px
        )
        nearer = [
            projected[o.tag_id][1]
            for o in view.tags
            if o.tag_id != tag.tag_id and o.depth < tag.depth and projected[o.tag_id][1] is not None
        ]
        out.append(TagVisibility(tag, corners, covered_fraction(corners, nearer), in_view))
    return out


def synthetic_records(
    world_msg,
    spec: PerceptionSpec | None = None,
    rng: np.random.Generator | None = None,
    known_ids: Iterable[int] | None = None,
) -> list[TagRecord]:
    """The records a perfect detector would send for one world message (map, bytes or WorldView).

    Raises DecodeError for a malformed world message. ``known_ids``: other tags are not reported.
    """
    spec = spec or PerceptionSpec()
    view = world_msg if isinstance(world_msg, WorldView) else parse_world(world_msg)
    known = None if known_ids is None else set(known_ids)
    records = []
    for vis in tag_visibility(view):
        if not vis.visible(spec.hide_fraction) or (known is not None and vis.tag.tag_id not in known):
            continue
        corners = vis.corners_px
        if spec.pixel_noise > 0:
            rng = rng if rng is not None else np.random.default_rng()
            corners = corners + rng.normal(0.0, spec.pixel_noise, size=corners.shape)
        records.append(
            TagRecord.from_arrays(
                vis.tag.tag_id, view.stamp_ns, corners, vis.tag.position, vis.tag.quaternion
            )
        )
    return records
