"""Detections of a distorted camera -> detections in ideal pixels, with the pose from a distortion-aware PnP.

The detector works on the observed image (its corners are observed pixels). Downstream of the edge
everything is in ideal pixels of the same K (common/camera.py), so each detection is rewritten:

    corners_ideal = K undistort(K^-1 corners_observed)          # cv2.undistortImagePoints [px]
    (R_ct, p_ct)  = solvePnP(tag corners, corners_observed, K, distortion, IPPE_SQUARE)

A pinhole camera's detections are returned unchanged (the same objects: bit-identical records).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from common.camera import CameraIntrinsics
from common.tags import tag_corners_local
from perception_edge.detect import Detection


def undistort_detection(det: Detection, camera: CameraIntrinsics, size_m: float) -> Detection | None:
    """One detection of ``camera`` in ideal pixels; None if the distortion-aware PnP fails."""
    obj = tag_corners_local(size_m)
    observed = np.asarray(det.corners, dtype=np.float64).reshape(4, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(
        obj, observed, camera.matrix, camera.dist_coeffs, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok or not np.all(np.isfinite(tvec)) or tvec[2, 0] <= 0:
        return None
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    cam = obj @ R.T + t
    reproj, _ = cv2.projectPoints(obj, rvec, tvec, camera.matrix, camera.dist_coeffs)
    rms = float(np.sqrt(np.mean(np.sum((reproj.reshape(4, 2) - observed.reshape(4, 2)) ** 2, axis=1))))
    ideal = camera.undistort_pixels(observed.reshape(4, 2))
    # replace(): whatever else the detector attaches to a detection is kept as it is
    return dataclasses.replace(
        det, corners=ideal, rotation=R, position=t, corner_depths=cam[:, 2].copy(), reprojection_px=rms
    )


def undistort_detections(
    detections: Sequence[Detection],
    camera: CameraIntrinsics,
    sizes: Mapping[int, float],
    default_size_m: float,
) -> list[Detection]:
    """Every detection in ideal pixels (pinhole camera: the input list itself)."""
    if not camera.distorted:
        return list(detections)
    out = []
    for det in detections:
        fixed = undistort_detection(det, camera, float(sizes.get(det.tag_id, default_size_m)))
        if fixed is not None:
            out.append(fixed)
    return out
