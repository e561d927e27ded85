"""Exact distance between the convex hulls of image point sets (eq. 13; ground truth, monitor).

All coordinates are image pixels [px]; a point set is an (N, 2) array whose convex hull over-approximates
an object's image (eq. 6). Repeated and collinear points are allowed. The relaxed distance (23) that the
MPC and the CBF use is :mod:`common.relaxed_distance`.
"""

from __future__ import annotations

import numpy as np

from common.errors import InvalidArgumentError
from common.validation import as_array

# --------------------------------------------------------------------------- exact distance (13)


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (Andrew's monotone chain), counter-clockwise, without repeated/collinear vertices."""
    pts = sorted(set(map(tuple, points.tolist())))
    if len(pts) <= 2:
        return np.array(pts, dtype=float)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=float)


def _origin_segment_distance(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Distance from the origin to segments p[k]-q[k] (K,2) -> (K,)."""
    d = q - p
    dd = np.einsum("ij,ij->i", d, d)
    t = np.where(dd > 0.0, -np.einsum("ij,ij->i", p, d) / np.where(dd > 0.0, dd, 1.0), 0.0)
    c = p + np.clip(t, 0.0, 1.0)[:, None] * d
    return np.hypot(c[:, 0], c[:, 1])


def polygon_distance(a, b) -> float:
    """Exact distance d(conv a, conv b) of eq. (13) between point sets a (N0,2), b (Nj,2) [px]; 0 if they meet.

    Computed as the distance of the origin to the hull of the Minkowski difference {a_i - b_l}.
    """
    pa = as_array(a, "a", (None, 2))
    pb = as_array(b, "b", (None, 2))
    if pa.shape[0] == 0:
        raise InvalidArgumentError("a", "needs at least one point")
    if pb.shape[0] == 0:
        raise InvalidArgumentError("b", "needs at least one point")
    diff = (pa[:, None, :] - pb[None, :, :]).reshape(-1, 2)
    hull = _hull(diff)
    if hull.shape[0] == 1:
        return float(np.hypot(*hull[0]))
    if hull.shape[0] == 2:
        return float(_origin_segment_distance(hull[:1], hull[1:])[0])
    nxt = np.roll(hull, -1, axis=0)
    # origin inside the counter-clockwise hull <=> on the left of (or on) every edge
    cross = hull[:, 0] * nxt[:, 1] - hull[:, 1] * nxt[:, 0]
    if np.all(cross >= 0.0):
        return 0.0
    return float(np.min(_origin_segment_distance(hull, nxt)))


# --------------------------------------------------------------------------- relaxed distance (23)
