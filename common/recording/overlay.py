"""The paper's Fig. 5 camera-view overlay, drawn with OpenCV on a synthetic canvas.

- occlusion zones: each occluder's image polygon grown by d_min (its Minkowski sum with a disk of
  radius d_min, i.e. the polygon filled and stroked with a 2 d_min wide pen), yellow, translucent: the
  occlusion-avoidance constraint (16) holds while the target's corners stay outside them;
- the target (tag 0) enclosed in a green box when it was detected in that frame (no box = lost);
- each detected tag's ID at its centre and its corners numbered 0..3 (TL TR BR BL);
- the desired corners as crosses, the time and the smallest distance as text.

Tags are drawn from the ground truth (robot/truth) as black squares with a white border on a grey
background: a canvas, not a rendering (no texture), so a report needs nothing but the bag.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

YELLOW = (0, 215, 255)  # BGR
GREEN = (0, 200, 0)
RED = (0, 0, 230)
BLUE = (200, 80, 0)
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
BACKGROUND = 170  # grey level of the canvas


def blank_canvas(width: int, height: int) -> np.ndarray:
    return np.full((height, width, 3), BACKGROUND, dtype=np.uint8)


def _pts(corners: np.ndarray, scale: float) -> np.ndarray:
    return np.round(np.asarray(corners, dtype=float).reshape(-1, 2) * scale).astype(np.int32)


def draw_tags(
    img: np.ndarray, tags: Mapping[int, np.ndarray], scale: float, in_front: Mapping[int, bool] | None = None
) -> None:
    """Truth tag polygons (4,2) [px]: black square with a white rim (tags behind the camera skipped)."""
    for tag_id, corners in sorted(tags.items(), key=lambda kv: -kv[0]):  # occluders over the target
        if in_front is not None and not in_front.get(tag_id, True):
            continue
        c = np.asarray(corners, dtype=float)
        if not np.all(np.isfinite(c)):
            continue
        centre = c.mean(axis=0)
        cv2.fillConvexPoly(img, _pts(centre + 1.25 * (c - centre), scale), WHITE, cv2.LINE_AA)
        cv2.fillConvexPoly(img, _pts(c, scale), BLACK if tag_id != 0 else (60, 30, 30), cv2.LINE_AA)


def draw_overlay(
    img: np.ndarray,
    truth: Mapping[int, np.ndarray],
    detected: Mapping[int, np.ndarray],
    d_min_px: float,
    desired: np.ndarray | None,
    scale: float = 1.0,
    target_id: int = 0,
    text: str = "",
) -> np.ndarray:
    """Draw the Fig. 5 overlay in place on ``img`` (already ``scale`` x the camera size) and return it.

    truth: {id: (4,2) truth corners [px]}, used for the occlusion zones; detected: {id: (4,2)} corners
    reported by the perception in this frame [px]."""
    zones = img.copy()
    pen = max(1, int(round(2 * d_min_px * scale)))
    for tag_id, corners in truth.items():
        if tag_id == target_id or not np.all(np.isfinite(corners)):
            continue
        p = _pts(corners, scale)
        cv2.fillConvexPoly(zones, p, YELLOW, cv2.LINE_AA)
        cv2.polylines(zones, [p], True, YELLOW, pen, cv2.LINE_AA)
    cv2.addWeighted(zones, 0.35, img, 0.65, 0.0, dst=img)
    for tag_id, corners in truth.items():  # the zone's outline, for contrast
        if tag_id != target_id and np.all(np.isfinite(corners)):
            cv2.polylines(img, [_pts(corners, scale)], True, YELLOW, 1, cv2.LINE_AA)
    if desired is not None:
        for u, v in _pts(desired, scale):
            cv2.drawMarker(
                img, (int(u), int(v)), BLUE, cv2.MARKER_CROSS, max(6, int(14 * scale)), 1, cv2.LINE_AA
            )
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, max(0.35, 0.6 * scale)
    for tag_id, corners in detected.items():
        c = np.asarray(corners, dtype=float)
        if not np.all(np.isfinite(c)):
            continue
        if tag_id == target_id:
            x, y, w, h = cv2.boundingRect(_pts(c, scale))
            m = max(3, int(6 * scale))
            cv2.rectangle(img, (x - m, y - m), (x + w + m, y + h + m), GREEN, 2, cv2.LINE_AA)
        cu, cv_ = _pts(c.mean(axis=0), scale)[0]
        cv2.putText(img, str(tag_id), (int(cu) - 6, int(cv_) + 6), font, 1.4 * fs, RED, 2, cv2.LINE_AA)
        for i, (u, v) in enumerate(_pts(c, scale)):
            cv2.circle(img, (int(u), int(v)), max(2, int(3 * scale)), RED, -1, cv2.LINE_AA)
            cv2.putText(img, str(i), (int(u) + 3, int(v) - 3), font, fs, RED, 1, cv2.LINE_AA)
    if text:
        cv2.putText(img, text, (8, 8 + int(24 * fs)), font, fs, BLACK, 1, cv2.LINE_AA)
    return img
