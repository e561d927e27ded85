"""Ground truth in the image: every tag's projected corners, their depths, exact target-occluder distances.

Projection (OpenCV pinhole, common/camera.py): a world corner P_w goes to the camera frame by
P_c = R_wc^T (P_w - p_wc) and to pixels by u = fx x/z + cx, v = fy y/z + cy [px]. Corners are
reported for every tag, also outside the image; a corner behind the camera (z <= 0) has no meaningful
pixel, so its pixel is reported as computed and its depth tells (z <= 0).

Distances: d(T, O_j) = exact Euclidean distance between the convex hulls of the target's and occluder
j's projected corners [px] (0 when they overlap), by common.geometry.polygon_distance; +inf when either
tag has a corner at z <= MIN_DEPTH (the image polygon does not exist).
"""

from __future__ import annotations

import math

import numpy as np

from common.geometry import polygon_distance

MIN_DEPTH = 1e-3  # [m]


def project_corners(
    corners_world: np.ndarray,
    cam_p: np.ndarray,
    cam_R: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(T,4,3) world corners -> ((T,4,2) pixels [px], (T,4) depths z [m])."""
    Pc = (corners_world - cam_p) @ cam_R
    z = Pc[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.empty(Pc.shape[:-1] + (2,))
    uv[..., 0] = fx * Pc[..., 0] / zs + cx
    uv[..., 1] = fy * Pc[..., 1] / zs + cy
    return uv, z


def distances(uv: np.ndarray, z: np.ndarray, target_index: int = 0) -> list[float]:
    """d(T, O_j) [px] for every other tag index, in order; +inf if a polygon is (partly) behind the camera."""
    out = []
    t_ok = bool(np.all(z[target_index] > MIN_DEPTH))
    for j in range(uv.shape[0]):
        if j == target_index:
            continue
        if not (t_ok and np.all(z[j] > MIN_DEPTH)):
            out.append(math.inf)
        else:
            out.append(float(polygon_distance(uv[target_index], uv[j])))
    return out
