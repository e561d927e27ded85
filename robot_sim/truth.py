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

MIN_DEPTH = 1e-3  # [m]

try:  # the core teammate's exact implementation
    from common.geometry import polygon_distance
except ImportError:  # pragma: no cover - fallback until common/geometry.py lands

    def _hull(p: np.ndarray) -> np.ndarray:
        pts = sorted(map(tuple, p))
        if len(pts) <= 2:
            return np.array(pts)

        def half(seq):
            out: list = []
            for q in seq:
                while (
                    len(out) >= 2
                    and (out[-1][0] - out[-2][0]) * (q[1] - out[-2][1])
                    - (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0])
                    <= 0
                ):
                    out.pop()
                out.append(q)
            return out

        lo, hi = half(pts), half(reversed(pts))
        return np.array(lo[:-1] + hi[:-1])

    def _separated(a: np.ndarray, b: np.ndarray) -> bool:
        for poly in (a, b):
            n = len(poly)
            for i in range(n):
                e = poly[(i + 1) % n] - poly[i]
                axis = np.array([-e[1], e[0]])
                pa, pb = a @ axis, b @ axis
                if pa.max() < pb.min() or pb.max() < pa.min():
                    return True
        return False

    def _point_segment(p, a, b) -> float:
        ab = b - a
        t = 0.0 if not ab.any() else min(max(float((p - a) @ ab / (ab @ ab)), 0.0), 1.0)
        return float(np.hypot(*(p - (a + t * ab))))

    def polygon_distance(a, b) -> float:
        """Exact distance between conv(a) and conv(b) [px]; 0 if they intersect (local fallback)."""
        ha, hb = _hull(np.asarray(a, float)), _hull(np.asarray(b, float))
        if not _separated(ha, hb):
            return 0.0
        best = math.inf
        for P, Q in ((ha, hb), (hb, ha)):
            for p in P:
                for i in range(len(Q)):
                    best = min(best, _point_segment(p, Q[i], Q[(i + 1) % len(Q)]))
        return best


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
